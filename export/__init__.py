"""export sub-package of dinoreg_edge."""
