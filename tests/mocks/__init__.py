"""Fakes for device tests: frame recordings, a GRBL simulator on a pty, a fake pyusb backend."""
