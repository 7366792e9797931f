"""TS-SatMVSNet: the slope-aware multi-view stereo network with RPC warping (docs/model.md).

One idea per module: features (FPN), warping (RPC lattice warp), cost_volume, regularization
(3D U-Net), regression (soft-argmin), hypotheses and sipm (stage ranges, slope-guided
partition), slope, height_correction (HCM), losses, model (assembly), data, train,
inference (tiling), radiometry, weights_file, memory (tile sizes that fit), allocator (freed memory
kept for reuse in one heap, then given back).
"""
