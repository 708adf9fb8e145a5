"""drivers.core: what every driver shares: transport, clock, data blocks, typed errors, processes, threads.
Also the Instrument Protocol that every instrument driver conforms to.
May import the standard library and third-party packages only (no other drivers module, no model)."""
