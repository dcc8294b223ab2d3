"""The built-in 2D detector (MediaPipe Holistic, optional extra `[detect]`): images / videos -> OpenPose JSON."""
