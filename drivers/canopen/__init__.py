"""drivers.canopen: the CAN bus: the master (SYNC, PDO decoding, commissioning) and the CANopen sensors.
The master's and the sensors' modules may import drivers.core only; the simulated nodes, the bus hub and the scripted
test peer are in canopen/sim/ (never imported by the master or the sensors)."""
