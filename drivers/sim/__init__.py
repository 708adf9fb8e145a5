"""Simulated instruments: each speaks its real instrument's wire protocol over a real transport
(a pseudo-terminal for the serial instruments, python-can's virtual bus for CAN) and is driven by
one simulated plant (`drivers.sim.plant`)."""
