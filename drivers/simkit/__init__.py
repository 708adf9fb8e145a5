"""drivers.simkit: what the simulators share: the pseudo-terminal port, the simulated plant, fault injection.
Used by the instrument simulators, the simulated-rig assembly (drivers.bench) and tests; never by a driver.
May import drivers.core and model."""
