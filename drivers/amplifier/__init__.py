"""drivers.amplifier: the power amplifier (HUBERT A1230, binary serial protocol): its driver and simulator.
driver.py and protocol.py may import drivers.core only; sim.py (its own reading of the protocol, a second witness) may
import drivers.core and drivers.simkit."""
