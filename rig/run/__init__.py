"""run: a test run on a rig: the protocol and its limits, the runner that sequences steps safely.
May import rig.session, drivers (through the RigLike Protocol) and model; never rig.live or above.
"""
