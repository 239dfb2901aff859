"""The teach-button and LED panel: a CiA 401 digital I/O node on CAN (framing, LED patterns, driver)."""
