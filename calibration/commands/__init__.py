"""`rigd` subcommands of the calibration package (``calibrate``)."""
