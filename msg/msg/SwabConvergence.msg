# How the live preview converges as the swab grows, published latched on
# ~/preview/convergence after each preview: one entry per preview since the swab began
# (cleared with the swab), oldest first.
std_msgs/Header header
uint32[] swab_points               # swab points the preview was computed from
float64[] error_rms_at_tumor_mm    # the ensemble's RMS registration error at the tumor centre
float64[] predicted_error_rms_mm   # the same, linearised from the swab's information (the guidance map's)
float64[] overall_risk_upper       # one-sided 95 % bound of the preview margin's risk
float64[] margin_volume_cm3        # the preview margin's volume
float64[] compute_time_s           # from the preview's start to its outputs
