"""runtime sub-package of dinoreg_edge."""
