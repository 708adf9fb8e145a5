"""drivers.bench: the assembled rig above the instruments: rig file, RigLike Protocol, Rig, FakeRig, and the
simulated-rig assembly (simulated.py builds it, simhost.py runs it in a process, faults.py schedules faults).
May import every drivers room and model; only simulated.py and simhost.py import simulators (rig_open.py lazily)."""
