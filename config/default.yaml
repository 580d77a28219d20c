# safemargin — the few settings most users change. Every other key keeps its default
# (see advanced.yaml). Use with: safemargin demo|plan --config config/default.yaml
seed: 1                      # master seed: same seed, same result, bit for bit
margin:
  alpha: 0.01                # risk tolerance: accepted probability of a positive margin
ensemble:
  n_registrations: 2000      # Nr (the paper: 25000, see --preset paper)
  noise_sd_mm: 1.0           # tool-tip measurement noise sigma
grid:
  spacing_mm: 0.4            # working grid around the tumor (0.2 works, ~8x the voxels)
