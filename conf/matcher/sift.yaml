# COLMAP's own SIFT extraction and matching: the detector-based baseline in the same pipeline.
# Pairs: exhaustive, or sequential (pairs=sequential, its window is COLMAP's overlap).
name: sift
resize_max: 1600        # COLMAP max_image_size
max_num_features: 8192
