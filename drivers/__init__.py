"""focusd.drivers: cameras and focus actuators behind two small interfaces."""
