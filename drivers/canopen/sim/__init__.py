"""drivers.canopen.sim: simulated CAN: the CiA 301 slave, the rig's sensor products, the bus hub/socketcand.
Also `scripted`, a recorded SDO peer for the sensor drivers' tests. Used by drivers.bench and tests only.
May import drivers.core and drivers.simkit; never drivers.canopen.master or .sensors (a second witness)."""
