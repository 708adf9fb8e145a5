"""catalog: the sessions of many benches in one Tiled catalog (docs/catalog.md).

Tiled (the Bluesky project's data service) is the catalog and the server: nothing here serves
HTTP or stores an index of its own. meta.py reads a session's searchable metadata with our
reader; adapter.py is the Tiled adapter for the session layout (its compound tables and texts,
which Tiled's HDF5 adapter does not serve), loaded by the Tiled server; server.py writes the
Tiled configuration and starts `tiled serve config`; client.py registers sessions (a pending
file beside a session the catalog could not take yet) and parses `--where` into Tiled queries;
views.py serves the reader's views of a session under each entry's `reader` node (through the
adapter) and remote.py reads them back through Tiled's client with the reader's API, node by
node (what `rig trend|report|fit|export --catalog` read). Uses rig.session; rig.cli builds on
it, handing rig.offline its sessions as rig.session.SessionSource.
"""
