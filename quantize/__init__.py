"""quantize sub-package of dinoreg_edge."""
