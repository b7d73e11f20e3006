"""Models learned from runs: the closed-loop LTI model (``lti``) and the per-axis ANNs (``ann``)."""
