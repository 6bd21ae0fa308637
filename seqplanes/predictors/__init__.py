"""What answers the pipeline's ``Predictor`` protocol: ``network`` (the trained network of ``seqplanes.model``),
``oracle`` (a synthetic sequence's ground truth, optionally perturbed) and ``ground_truth`` (the ground truth of
evaluation pairs and frames, which checks the benchmark)."""
