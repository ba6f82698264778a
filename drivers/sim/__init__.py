"""focusd.drivers.sim: a simulated camera whose pictures obey thin-lens optics."""
