"""Simulated plants: the USV (:mod:`.usv`) and the differential-drive robot (:mod:`.robot`)."""
