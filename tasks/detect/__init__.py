"""2D keypoint detection: mapping a detector's landmarks onto the OpenPose layouts (pure numpy, no detector)."""
