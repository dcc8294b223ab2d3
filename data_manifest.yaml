# The catalog: every array the pipeline writes, and every bundled asset.
# `artifacts` is GENERATED from the stage table (totalcapture/pipeline/stages/__init__.py): do not edit it here; edit
# the stage's declaration and run `totalcapture stages --write-manifest` (tests/pipeline/engine/test_catalog.py
# checks that they agree). `assets` below is kept by hand.
# dims: named dims. A per-frame stage's arrays start with `frame` (the chunk axis); a reduction's arrays have dims of
# their own (e.g. [component, vertex, xyz], [sequence, param]) and no frame axis. chunks: -1 = whole dim;
# compressor: zstd | blosc | none. Every stage instance also holds `_status` int8, `_error` str and `_stamp` str over
# `frame` (over `task`, length 1, for a reduction) and the coordinate `frame`, written by the store itself.
artifacts:
  detect:
    keypoints2d:
      dims: [frame, view, person, keypoint, xyc]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: "the built-in detector's (MediaPipe) BODY_25 + HAND_21 x 2 + FACE_70 keypoints of every person of the fitting cameras (person: a view's people, detect.max_people of them), pixels (distorted image), confidence; NaN,NaN,0 = missing (and padding)"
    person_id:
      dims: [frame, view, person]
      dtype: int32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "the per-camera track of each detection (the OpenPose person_id); -1 = padding"
    people_count:
      dims: [frame, view]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "people detected, -1 no image (past the video's end, or unreadable)"
  ingest:
    detections2d:
      dims: [frame, person, view, keypoint, xyc]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: "OpenPose 2D detections of the fitting cameras, pixels (distorted image), confidence; NaN,NaN,0 = missing"
    people_count:
      dims: [frame, view]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "number of people OpenPose reported per view (-1 = no file)"
    body3d:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "coarse body keypoints of each person from the association (max_people > 1), metres, world; NaN otherwise (and for non-body keypoints)"
    person_views:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "views in which each person has a detection (0 = empty slot)"
    persons_found:
      dims: [frame]
      dtype: int16
      chunks: [1]
      compressor: zstd
      description: "3D persons the association found (max_people > 1; -1 = association not run)"
    persons_dropped:
      dims: [frame]
      dtype: int16
      chunks: [1]
      compressor: zstd
      description: "persons beyond max_people, the least supported, left out (logged)"
    detections_ignored:
      dims: [frame]
      dtype: int16
      chunks: [1]
      compressor: zstd
      description: "detections with keypoints but too few confident body keypoints, ignored"
    detections_unassigned:
      dims: [frame]
      dtype: int16
      chunks: [1]
      compressor: zstd
      description: "usable detections that belong to no person (false detections, unverifiable views)"
    hands_dropped:
      dims: [frame]
      dtype: int16
      chunks: [1]
      compressor: zstd
      description: "hands dropped because their wrist disagrees with the body's (a hand of another person)"
    persons_few_views:
      dims: [frame]
      dtype: int16
      chunks: [1]
      compressor: zstd
      description: "persons seen by fewer than ingest.fit_min_views views (bystanders): reported, not fitted"
  track:
    frames:
      dims: [seq_frame]
      dtype: int32
      chunks: [-1]
      compressor: zstd
      description: "frame number of each row of the other track arrays"
    source:
      dims: [seq_frame, person]
      dtype: int16
      chunks: [-1, -1]
      compressor: zstd
      description: "the ingest person (association order) in each track slot per frame; -1 = none (free slot, coasting track)"
    track_id:
      dims: [seq_frame, person]
      dtype: int32
      chunks: [-1, -1]
      compressor: zstd
      description: "identity of the track in each slot per frame (0.. in order of first appearance); -1 where source is -1"
    new_ids:
      dims: [seq_frame]
      dtype: int16
      chunks: [-1]
      compressor: zstd
      description: "identities started per frame"
    ended_early:
      dims: [seq_frame]
      dtype: int16
      chunks: [-1]
      compressor: zstd
      description: "tracks ended per frame to make room for a new person (their identity not kept, logged)"
    merged_with:
      dims: [seq_frame, person]
      dtype: int16
      chunks: [-1, -1]
      compressor: zstd
      description: "the slot whose person this slot's unobserved track merged into per frame (two people seen as one, logged); -1 = none"
    split_with:
      dims: [seq_frame, person]
      dtype: int16
      chunks: [-1, -1]
      compressor: zstd
      description: "the slot whose ingest person this slot shares per frame (a merge undone: each takes the views nearest its prediction, logged); -1 = none"
    source_views:
      dims: [seq_frame, person, view]
      dtype: int8
      chunks: [-1, -1, -1]
      compressor: zstd
      description: "1 where the slot uses its source person's detection of the view; 0 where a split gave the view to the other slot"
  triangulate:
    keypoints3d:
      dims: [frame, person, keypoint, xyzc]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "triangulated keypoints (TOTAL_137 layout), metres, world frame, plus confidence; NaN = unsupported; the built-in detector's hands (and face, if configured) without its learned offsets (triangulate.detector_offsets)"
    inlier_views:
      dims: [frame, person, keypoint]
      dtype: int16
      chunks: [1, -1, -1]
      compressor: zstd
      description: "number of inlier views per keypoint"
    reprojection_error:
      dims: [frame, person, keypoint]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "mean reprojection error over the inlier views, pixels; NaN = unsupported"
    face_views:
      dims: [frame, person, view, keypoint, xyc]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: "the face and hand detections the fits match in 2D: face keypoints without a 3D point in the views that see the face's front, hand keypoints without one in the views whose hand hangs from the body's wrist; pixels (distorted image), confidence; NaN elsewhere"
  uncertainty:
    sigma:
      dims: [frame, person, keypoint]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "expected RMS 3D error of each triangulated keypoint, propagated from the detections' noise through the supporting views, metres; NaN = not triangulated"
    views:
      dims: [frame, person, keypoint]
      dtype: int16
      chunks: [1, -1, -1]
      compressor: zstd
      description: "views whose detection supports the point"
    jitter:
      dims: [frame, person, keypoint]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "distance of the keypoint from the midpoint of its neighbours in time (half the second difference), metres; NaN at the ends / gaps"
  pointcloud:
    points:
      dims: [frame, point, xyz]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "voxel-downsampled cloud, metres, world frame, padded with NaN beyond count"
    normals:
      dims: [frame, point, xyz]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "unit normals of the points (NaN padding)"
    count:
      dims: [frame]
      dtype: int32
      chunks: [1]
      compressor: zstd
      description: "number of valid points; 0 = no usable cloud, ICP skipped"
  silhouettes:
    masks:
      dims: [frame, view, mask_y, mask_x]
      dtype: uint8
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "person masks of the fitting views, image size / silhouettes.reduction: 1 person, 0 background, 255 no silhouette"
    source:
      dims: [frame, view]
      dtype: int8
      chunks: [1, -1]
      compressor: zstd
      description: "where each mask comes from: 0 none, 1 background subtraction, 2 segmentation"
  fit_torso:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
  fit_keypoints:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
  identity:
    params:
      dims: [person, param]
      dtype: float64
      chunks: [-1, -1]
      compressor: zstd
      description: "the sequence identity (its identity columns; the rest is the first key frame's pose)"
    key_frames:
      dims: [person, key_frame]
      dtype: int32
      chunks: [-1, -1]
      compressor: zstd
      description: "frame numbers of the key frames of the joint identity fit (-1 = unused)"
    fixed:
      dims: [person]
      dtype: int8
      chunks: [-1]
      compressor: zstd
      description: "1 = later stages hold this identity fixed; 0 = they fit identity per frame (mode per_frame)"
    cost:
      dims: [person]
      dtype: float32
      chunks: [-1]
      compressor: zstd
      description: "final cost of the joint fit (half the sum of squared residuals in sigmas); NaN in per_frame mode"
    track_id:
      dims: [person]
      dtype: int32
      chunks: [-1]
      compressor: zstd
      description: "the track (several people) whose frames the identity is fitted from; later stages hold it only where the slot holds that track; -1 = single person"
  fit_icp_1:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
  fit_icp_2:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
  flow_1:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
    propagated:
      dims: [frame, person, candidate, flow_vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: "vertices of the previous pass at t-1 and t+1 moved into frame t by optical flow and triangulated, metres; NaN = not propagated"
    support:
      dims: [frame, person, candidate, flow_vertex]
      dtype: int16
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "views whose consistent flow supports each propagated vertex (0 = none)"
    filled:
      dims: [frame, person]
      dtype: int8
      chunks: [1, -1]
      compressor: zstd
      description: "1 = the previous pass had no fit here (e.g. missing detections); filled from the propagated neighbours"
  flow_2:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
    propagated:
      dims: [frame, person, candidate, flow_vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: "vertices of the previous pass at t-1 and t+1 moved into frame t by optical flow and triangulated, metres; NaN = not propagated"
    support:
      dims: [frame, person, candidate, flow_vertex]
      dtype: int16
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "views whose consistent flow supports each propagated vertex (0 = none)"
    filled:
      dims: [frame, person]
      dtype: int8
      chunks: [1, -1]
      compressor: zstd
      description: "1 = the previous pass had no fit here (e.g. missing detections); filled from the propagated neighbours"
  flow_3:
    params:
      dims: [frame, person, param]
      dtype: float64
      chunks: [1, -1, -1]
      compressor: zstd
      description: "packed model parameters (BodyModel.param_slices order)"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "posed output vertices, metres, world frame"
    keypoints:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "model keypoints in the TOTAL_137 layout, metres (NaN where the model has none)"
    costs:
      dims: [frame, person, term]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "final cost per term (keypoints, icp, seam, prior, vertices), sum of squared residuals in sigmas"
    iterations:
      dims: [frame, person]
      dtype: int16
      chunks: [1, -1]
      compressor: zstd
      description: "Levenberg-Marquardt iterations"
    icp_matches:
      dims: [frame, person]
      dtype: int32
      chunks: [1, -1]
      compressor: zstd
      description: "ICP correspondences in the last solve (0 = no ICP term)"
    propagated:
      dims: [frame, person, candidate, flow_vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1, -1]
      compressor: zstd
      description: "vertices of the previous pass at t-1 and t+1 moved into frame t by optical flow and triangulated, metres; NaN = not propagated"
    support:
      dims: [frame, person, candidate, flow_vertex]
      dtype: int16
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "views whose consistent flow supports each propagated vertex (0 = none)"
    filled:
      dims: [frame, person]
      dtype: int8
      chunks: [1, -1]
      compressor: zstd
      description: "1 = the previous pass had no fit here (e.g. missing detections); filled from the propagated neighbours"
  joint_uncertainty:
    std:
      dims: [frame, person, keypoint, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "how sure each keypoint of the final fit (flow_3) is: per-axis standard deviation (world x, y, z) of its error, metres, from the fit's Gauss-Newton covariance with the targets' noise, calibrated on the simulator's dev seeds; NaN where there is no fit or no such model keypoint"
    misfit:
      dims: [frame, person, group]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "per-axis RMS misfit of the fit to its targets per group (body, hands, face) beyond the triangulation's noise, metres; NaN for a group without targets"
  adam_targets:
    vertex_index:
      dims: [keypoint, support]
      dtype: int32
      chunks: [-1, -1]
      compressor: zstd
      description: "learned detection regressor (paper 5.1), vertices of each keypoint's row (indices into fit_icp_2.vertices); -1 = unused"
    weight:
      dims: [keypoint, support]
      dtype: float64
      chunks: [-1, -1]
      compressor: zstd
      description: "weights of those vertices (>= 0, each learned row sums to 1; 0 = unused); keypoint k = sum_j weight[k, j] * vertices[vertex_index[k, j]]"
    learned:
      dims: [keypoint]
      dtype: int8
      chunks: [-1]
      compressor: zstd
      description: "1 = row learned; 0 = too few valid detections (min_samples) or none near the mesh, row empty"
    samples:
      dims: [keypoint]
      dtype: int32
      chunks: [-1]
      compressor: zstd
      description: "frames with a valid detection of the keypoint among the frames used"
    rms_learned:
      dims: [keypoint]
      dtype: float32
      chunks: [-1]
      compressor: zstd
      description: "RMS distance of the learned regressor's keypoint to the detections over the frames used, metres; NaN = not learned"
    rms_model:
      dims: [keypoint]
      dtype: float32
      chunks: [-1]
      compressor: zstd
      description: "the same for the fit's own (hand-made) keypoints, metres"
    cv_rms_learned:
      dims: [keypoint]
      dtype: float32
      chunks: [-1]
      compressor: zstd
      description: "RMS distance to held-out subjects' detections of the target learned without them (adam.targets.cv_folds), metres; NaN = not checked"
    cv_rms_model:
      dims: [keypoint]
      dtype: float32
      chunks: [-1]
      compressor: zstd
      description: "the same for the fit's own (hand-made) keypoints on the same samples, metres; a target is learned only where cv_rms_learned is the lower"
    sequence_used:
      dims: [sequence]
      dtype: int8
      chunks: [-1]
      compressor: zstd
      description: "per dataset sequence (dataset order) 1 = used; 0 = excluded (no usable fit)"
    sequence_frames:
      dims: [sequence]
      dtype: int32
      chunks: [-1]
      compressor: zstd
      description: "frames of each sequence used"
    sequence_failed:
      dims: [sequence]
      dtype: int32
      chunks: [-1]
      compressor: zstd
      description: "frames of each sequence not used because the fit failed (not finished, or off its detections by more than max_fit_error_m)"
  adam_delta:
    offsets:
      dims: [frame, person, vertex]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "clothes and hair (paper 5.2), displacement of each fit_icp_2 vertex along its normal onto the cloud, metres; NaN = empty slot"
    matched:
      dims: [frame, person, vertex]
      dtype: int8
      chunks: [1, -1, -1]
      compressor: zstd
      description: "1 = the vertex had a cloud correspondence within the distance and normal-angle gates"
    vertices:
      dims: [frame, person, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1, -1]
      compressor: zstd
      description: "the displaced surface (fit vertices + normals * offsets), metres, world frame"
  adam_shape:
    mean:
      dims: [vertex, xyz]
      dtype: float64
      chunks: [-1, -1]
      compressor: zstd
      description: "mean unposed (rest-pose) Δ-fitted mesh of the population, metres (paper 5.3)"
    components:
      dims: [component, vertex, xyz]
      dtype: float32
      chunks: [1, -1, -1]
      compressor: zstd
      description: "orthonormal PCA directions of the unposed meshes, by variance (mesh = mean + sum_k c_k stddev_k components_k)"
    stddev:
      dims: [component]
      dtype: float64
      chunks: [-1]
      compressor: zstd
      description: "standard deviation of the unposed meshes along each component, metres"
    explained_variance_ratio:
      dims: [component]
      dtype: float64
      chunks: [-1]
      compressor: zstd
      description: "share of the meshes' total variance each component explains"
    sequence_meshes:
      dims: [sequence]
      dtype: int32
      chunks: [-1]
      compressor: zstd
      description: "unposed meshes each dataset sequence contributed (frames x persons with a fit and a Δ)"
    reconstruction_rms:
      dims: [sequence]
      dtype: float32
      chunks: [-1]
      compressor: zstd
      description: "RMS vertex distance of each sequence's meshes to their K-component reconstruction, metres; NaN = none"

assets:  # bundled files (generated by `totalcapture models build`; see assets/NOTICE). sha256 checked by tests.
  anny_groundtruth:
    path: assets/anny_groundtruth.npz
    source: anny==0.6.2
    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)
    sha256: 2ed1e7ccf287230c3d203626d75c924b32e13235c75f814610a4ab328607980c
    description: full Anny mesh and rig (ground truth for the simulator)
  anny_body:
    path: assets/anny_body.npz
    source: anny==0.6.2
    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)
    sha256: 6cc9cb363cb94bcfe4adf3af636c6a7c0118e31f580a3cac7de0a574b2b87249
    description: Anny body re-meshed (quadric decimation), SMPL-like 24 joints
  anny_face:
    path: assets/anny_face.npz
    source: anny==0.6.2
    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)
    sha256: 0eaff103720c085421ed7ade415e52e0dee294e938850109145a1f79ac122971
    description: Anny head part, full resolution, 52 facial actions
  anny_hand_left:
    path: assets/anny_hand_left.npz
    source: anny==0.6.2
    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)
    sha256: f3684b9b1393909529046be0fd2520002c2bafb4ecd86b6513ca3a3d5d5ff605
    description: Anny hand left part, full resolution, 16 joints
  anny_hand_right:
    path: assets/anny_hand_right.npz
    source: anny==0.6.2
    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)
    sha256: 0c1e3ae03d63c52e192215eef01b2ff5635a2d98faa179d1cb8c862a3f0091d9
    description: Anny hand right part, full resolution, 16 joints
  anny_regions:
    path: assets/anny_regions.npz
    source: anny==0.6.2
    license: Apache-2.0 (Anny code) / CC0-1.0 (MakeHuman assets)
    sha256: 8c29c5e91ca4c0a47c6358727bfca95f53da72b031e180dc5b174200b658b98d
    description: region masks the face and hand parts replace (body part and full mesh)
  adam:
    path: assets/adam.npz
    source: "totalcapture simulate-dataset POP --subjects 70 --poses 5 --held-out 8 --seed 0 --preset realistic; totalcapture adam build POP/dataset.yaml --work W --out adam70.npz --components 40; totalcapture simulate-dataset DPOP --subjects 24 --poses 3 --held-out 6 --seed 28 --width 960 --height 540 --preset realistic --workers 1; python benchmarks/bench_detector_targets.py --population DPOP --components 20 --dev 2 --workers 1 --keep K (writes K/models/bundled_detector_targets.npz: adam70's shape space with the targets learned from the built-in detector); totalcapture adam detector-targets adam70.npz K/models/bundled_detector_targets.npz --out adam_dt.npz; totalcapture simulate-dataset TPOP --subjects 24 --poses 3 --held-out 0 --seed 28 --width 1920 --height 1080 --preset realistic --workers 2; totalcapture adam build TPOP/dataset.yaml --work TW --out anch1080.npz --config det_anchor.yaml --anchor truth --components 20 --workers 1 (det_anchor.yaml: {detect: {mode: always, max_people: 1}, ingest: {max_people: 1}, adam: {targets: {candidates: per_sample, hand_radius: 0.025}}}); totalcapture adam detector-targets adam_dt.npz anch1080.npz --rows body,head --out assets/adam.npz"
    license: CC0-1.0 (derived from the Anny assets through the project's simulated population)
    sha256: 8368cc23c34609b11b613ee34f213c5dc891ddbc24a4777d06c03f554fd75fe1
    description: Adam built from the project's simulated population at the paper's scale (70 clothed subjects x 5 poses, K = 40) under the realistic preset (detections of the simulator's own keypoint definition with detector-like noise, a wide population), 82 learned keypoints (those that beat the hand-made ones on held-out subjects per adam.targets.cv_folds; the jaw line keeps the hand-made landmarks, adam.targets.learn_contour); the Table 1 build of benchmarks/bench_table1.py --subjects 70 --poses 5 --held-out 8 --components 40 --preset realistic; with detection targets for the built-in detector (the 25 BODY_25 keypoints, learned from MediaPipe Holistic's detections on 24 x 3 training renders at 1920 x 1080 against fits of the population's truth, adam build --anchor truth), which the fits of that detector's detections match while reporting the model's own keypoints
  detector_offsets:
    path: assets/detector_offsets.npz
    source: "totalcapture benchmark TRAIN --split dev --seeds 11,12,13,14 --noise realistic --config C --until triangulate --workers 2 --width 1920 --height 1080 (C: {detect: {mode: always, max_people: 1}, ingest: {max_people: 1}, triangulate: {detector_offsets: []}}); python -m totalcapture.pipeline.build.detector_offsets TRAIN --out assets/detector_offsets.npz"
    license: CC0-1.0 (learned by the project from the built-in detector on its own simulated renders)
    sha256: b8a070415fa125f7b9c57c1f28fb844d7e6f40e48572fd24c6206920e04cd0c4
    description: the built-in detector's (MediaPipe Holistic, mediapipe 0.10.14) constant hand and face keypoint offsets from the simulator's keypoint definition, in the palm's and the head's own frames, learned from 32 frames of 4 realistic 1920 x 1080 renders (training seeds 11-14, neither dev nor test); triangulate.detector_offsets takes them off the detector's triangulated hands (by default) and face
