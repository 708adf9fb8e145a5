"""drivers.flowmeter: the flow meter (Modbus RTU): its register maps, its driver and its simulator.
registers.py and driver.py may import drivers.core only; sim.py may import drivers.core, drivers.simkit and
this folder's register maps (the shared mechanical codec), sim_*.py too; never the driver."""
