"""bench sub-package of dinoreg_edge."""
