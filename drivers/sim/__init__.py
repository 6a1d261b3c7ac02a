"""The simulated rig: device emulators that speak the real wire protocols, and the
world they act on. :func:`drivers.sim.rig.SimRig` starts all of it from config."""
