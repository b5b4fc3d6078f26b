"""dinoreg-edge: embedded edge deployment package for DINOReg point-cloud registration.

Sub-packages (one per top-level folder of the repository):
``calib`` (cameras, LiDAR extrinsics, calibration files), ``runtime`` (torch-free inference),
``devices`` (frame sources), ``model`` (PyTorch reference model), ``export`` (ONNX bundles),
``quantize`` (INT8), ``bench`` (benchmarks and metrics).
"""

__version__ = "0.1.0"
