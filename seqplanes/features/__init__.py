"""Keypoints, the second stage: SIFT extraction and matching, two-view hypotheses by LO-RANSAC, the pose rule.

``sift`` (every pycolmap feature call: ``SiftMatcher``), ``verify`` (the choice between the network's pose and the
keypoints', and ``verify_pair``, which the pipeline and the evaluation both call), ``calibration`` (the focal
length estimated from the frames' matches).
"""
