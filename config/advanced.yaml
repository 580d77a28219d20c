# safemargin — every configuration key with its default. All keys are optional; unknown
# keys are errors. Command-line flags override the file; --preset paper is applied first.
seed: 1                        # master seed (ensemble draws, target downsampling)
grid:
  spacing_mm: 0.4              # isotropic working grid around the tumor (mm), [0.05, 5]
  roi_padding_mm: 15.0         # grid extent beyond the tumor's bounding box (mm)
surface:
  smoothing_iterations: 10     # Taubin smoothing of the extracted kidney surface
registration:
  icp:
    metric: point_to_plane     # point_to_plane (closest point on the mesh) | point_to_point (paper)
    max_iterations: 60
    tol_rotation_rad: 0.0001   # converged when an update rotates less than this ...
    tol_translation_mm: 0.001  # ... and translates less than this,
    tol_rmse_relative: null    # or when the RMSE changes by less than this fraction (null: 1e-4 for
                               # point_to_plane, 1e-5 for point_to_point, which crawls)
    max_correspondence_mm: null  # ignore correspondences farther than this (null: keep all)
    surface_offset_prior_mm: null  # estimate a constant offset of the swabbed surface along its
                               # normals with the pose, under a N(0, tau^2) prior of this tau (mm)
                               # (segmentation too large/small, tool indenting); null: none
    tool_offset_prior_mm: null # estimate a tool-tip offset along the tool axis with the pose,
                               # under a N(0, tau^2) prior (mm); needs the swab's orientations
                               # (CSV qx,qy,qz,qw; the node's measured_cp); null: none
  nominal:
    start_rotations_deg: [10.0, 20.0]  # multi-start offsets about each axis, both signs
    max_fit_rmse_mm: 3.0       # registration fails above this RMSE
    min_points: 20             # fewest swab points accepted
  target_points:               # point_to_point only: random target vertices (both null: all)
    count: null
    fraction: null
  ensemble_grid_mm: 1.0        # point_to_plane ensemble: O(1) signed-distance grid cell (mm), ~40x
                               # faster ICP; null: exact search for every member (the bit-for-bit
                               # reference, about a minute for 25 000 members)
  ensemble_grid_calibration: 250  # with the grid: members also registered exactly and kept; every
                               # other member carries one of their exact-minus-grid differences,
                               # so the risk matches the exact ensemble's within Monte-Carlo error.
                               # 0: raw grid (spread ~2 % small, risk 13-18 % low: not for planning)
  model_check:                 # is the swab explained by rigid registration + white noise?
    enabled: true
    simulations: 99            # white-noise swabs that calibrate the statistics (p resolution 1/100)
    level: 0.01                # flagged when the combined p-value is at most this
    neighbours: 8              # k of the spatial statistic's nearest-neighbour graph
    on_inconsistent: warn      # warn: plan and say the risk is not a guarantee | refuse
ensemble:
  n_registrations: 25000       # Nr, [1, 1000000]; alpha * Nr must be at least 20
  noise_sd_mm: auto            # sigma of the fresh N(0, sigma^2 I) noise added to every swab point:
                               # auto = estimated from the nominal registration's residuals
                               # (RMSE * sqrt(N / (N - 6))); a number = the configured sigma (mm)
  noise_sd_from_residuals: true  # with a number: the estimate may raise it (it is a floor);
                               # false: use the number as given
  bootstrap: false             # resample the swab points with replacement per member
  perturb_rotation_deg: [5.0, 5.0, 5.0]    # start perturbation half-ranges (rotation vector)
  perturb_translation_mm: [5.0, 5.0, 5.0]  # ... and translation, about the swab centroid
  wrong_fit_factor: 1.5        # wrong fit: RMSE > factor * sqrt(nominal^2 + sigma^2)
  error_sources:               # errors the swab cannot show, drawn afresh for every member
    tool_offset_sd_mm: 0.0     # constant tool-tip offset (calibration or kinematic error), per axis
    segmentation_offset_sd_mm: 0.0  # the segmented surface offset along its normals
    deformation_sd_mm: 0.0     # smooth tissue displacement around the tumor, per axis (0: off)
    deformation_length_mm: 20.0  # its correlation length (squared-exponential kernel)
margin:
  alpha: 0.01                  # risk tolerance, (0, 1)
  f_max: 0.8                   # largest fraction moved per iteration, (0, 1]
  stop_on_upper_bound: true    # stop when the one-sided 95 % Clopper-Pearson upper bound of the
                               # risk is <= alpha (false: when the estimate is)
  criterion: surface           # surface: tumor left behind when a shell voxel's cube, moved by the
                               # member, meets a tumor voxel's cube (touching counts) | centre: its
                               # centre lands in a tumor voxel (half a voxel optimistic)
  nearest_rule: mahalanobis    # mahalanobis (nearest in Mahalanobis distance) | euclidean (paper)
  transfer_base: at_risk       # at_risk (voxels that can hit) | shell (paper)
  max_iterations: 5000
  exclude_wrong_fits: false    # true: leave wrong-fit members out of the risk (stated in the report)
  quantisation_variance: false # true: add h^2/12 per axis to the ranking covariance (the old rule)
  methods: both                # variable | uniform | both
structures: []                # structures the cut must not enter, each scored under the ensemble, e.g.
                               #   - segment: collecting system   # a segment of the segmentation
                               #     tolerance: 0.05              # accepted probability of entering it
                               #     file: null                   # another .seg.nrrd that holds it
report:
  calibration: null             # a `safemargin validate` validate.json to show in report.html
