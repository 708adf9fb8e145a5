"""The test protocols shipped with meha-rig (YAML files; see docs/protocols.md).

`rig.protocol.resolve("sweep_200Hz.yaml")` finds them from any directory.
"""
