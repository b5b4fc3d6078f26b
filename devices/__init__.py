"""devices sub-package of dinoreg_edge."""
