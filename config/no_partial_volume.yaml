# The tumor scored as its segmented voxels alone, without the partial-volume band
# (grid.tumor_partial_volume). For comparison: the band is in the model by default
# (docs/validation.md, the calibration curve).
grid:
  tumor_partial_volume: false
