"""model sub-package of dinoreg_edge."""
