"""drivers: the rig's instruments (one folder each: codec, driver, simulator) and the assembled rig.
Rooms: core/ (shared), simkit/ (simulator-side shared), siggen/, amplifier/, flowmeter/, canopen/, bench/.
May import model only; rig/ builds on it (drivers imports nothing from rig)."""
