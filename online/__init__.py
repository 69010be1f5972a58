"""Network, warping, losses, trainer, metrics, SGBM baseline and Rerun streaming."""
