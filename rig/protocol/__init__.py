"""protocol: a YAML test protocol read, validated and expanded into a plan of steps (schema,
expand, plan), checked against the rig's limits and the cylinder's stroke (limits, stroke, load).
Imports the session and the drivers' vocabulary only; rig.run runs what it makes."""
