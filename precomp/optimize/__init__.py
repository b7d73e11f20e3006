"""Reference optimization: stage 1 (time law on the LTI model) and stage 2 (refinement through the ANNs)."""
