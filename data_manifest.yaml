# The catalog: every array the pipeline writes, and every bundled asset, declared once.
# dims: named dims (the first, `frame`, is the chunk axis); chunks: -1 = whole dim; compressor: zstd | blosc | none.
# Every stage instance also holds `_status` (frame,) int8 and `_error` (frame,) str, written by the store itself.
artifacts:
  ingest:
    detections2d:
      dims: [frame, person, view, keypoint, xyc]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: OpenPose 2D detections of the fitting cameras, pixels (distorted image), confidence; NaN,NaN,0 = missing
    people_count:
      dims: [frame, view]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: number of people OpenPose reported per view (-1 = no file)
  triangulate:
    keypoints3d:
      dims: [frame, person, keypoint, xyzc]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: triangulated keypoints (TOTAL_137 layout), metres, world frame, plus confidence; NaN = unsupported
    inlier_views:
      dims: [frame, person, keypoint]
      dtype: int16
      chunks: [1, -1, -1]
      compressor: zstd
      description: number of inlier views per keypoint
    reprojection_error:
      dims: [frame, person, keypoint]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: mean reprojection error over the inlier views, pixels; NaN = unsupported
assets: {}
