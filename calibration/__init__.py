"""Board detection, calibration, collinear rectification, calibration files, rectify stage."""
