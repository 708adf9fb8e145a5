"""drivers.siggen: the signal generator (Keysight 33500B over SCPI): its driver and its simulator.
driver.py may import drivers.core only; sim*.py (a second witness of the SCPI semantics, not sharing the
driver's command table) may import drivers.core and drivers.simkit."""
