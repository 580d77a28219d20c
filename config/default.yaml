# safemargin — the few settings most users change. Every other key keeps its default
# (see advanced.yaml). Use with: safemargin demo|plan --config config/default.yaml
seed: 1                      # master seed: same seed, same result, bit for bit
margin:
  alpha: 0.01                # risk tolerance: accepted probability of leaving tumor behind
ensemble:
  n_registrations: 25000     # Nr; alpha * Nr must be at least 20
  noise_sd_mm: auto          # tool-tip noise sigma: auto (from the residuals) or mm
grid:
  spacing_mm: 0.4            # working grid around the tumor (0.2 works, ~8x the voxels)
