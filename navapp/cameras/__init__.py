"""Frame sources: webcams, browser uploads, live recording (the simulated rig: navapp.sim)."""
