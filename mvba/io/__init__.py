"""File formats and I/O: atomic outputs, COLMAP (via pycolmap), PLY (via open3d), JSON, TUM."""
