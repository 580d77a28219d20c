# Result of one margin computation, published latched on ~/margin_risk.
# Per-vertex arrays are aligned with the points of the ~/margin_mesh TRIANGLE_LIST marker
# (one value per marker point).
std_msgs/Header header
float64 tolerance              # requested risk tolerance alpha
float64 overall_risk           # fraction of the ensemble with a positive margin
float64 overall_risk_upper     # one-sided 95 % Clopper-Pearson upper bound of overall_risk
uint32 n_registrations         # ensemble size Nr
string method                  # variable | uniform
float64 margin_volume_cm3
float64 kidney_in_margin_cm3
float64 mahalanobis_mean       # final-shell Mahalanobis distance, mean
float64 mahalanobis_std
float64 registration_rmse_mm   # nominal registration RMSE
float64 compute_time_s
float32[] vertex_thickness_mm
float32[] vertex_point_risk
bool model_consistent          # the model check: the swab is explained by rigid registration + white noise
float64 model_check_p          # its p-value (calibrated by simulated white-noise swabs); NaN when the check is off
string model_check             # the verdict in words; when inconsistent: "the risk is not a guarantee"
# Structures at risk (the case's; the built-in phantom's collecting system), one entry each,
# under this margin: the probability that the removed tissue meets it.
string[] structure_names
float64[] structure_tolerances
float64[] structure_risks          # fraction of the ensemble under which the cut enters it
float64[] structure_risk_uppers    # its one-sided 95 % Clopper-Pearson upper bound
bool[] structure_conflicts         # that bound exceeds the tolerance: a conflict with the tumor's alpha
# The swab this margin was computed from, and the ensemble's RMS registration error at the
# tumor centre (mm): on ~/preview/margin_risk, how the margin converges as the swab grows.
uint32 swab_points
float64 error_rms_at_tumor_mm
