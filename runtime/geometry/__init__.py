"""Torch-free geometry preprocessing: depth to points, voxel subsampling, the KPConv pyramid."""
