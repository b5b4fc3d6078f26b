"""calib sub-package of dinoreg_edge."""
