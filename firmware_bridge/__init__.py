"""The link from the car computer to the actuators: wire protocol, host bridges chosen by
URL, microcontroller firmware, firmware emulators and calibration. No torch."""
