%YAML:1.0
---
names:
  - "01"
  - "02"
K_01: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [ 1.1e+03, 0., 9.6e+02, 0., 1.1e+03, 5.4e+02, 0., 0., 1. ]
dist_01: !!opencv-matrix
  rows: 1
  cols: 5
  dt: d
  data: [ -0.05, 0.01, 0., 0., 0. ]
K_02: !!opencv-matrix
  rows: 3
  cols: 3
  dt: d
  data: [ 1.2e+03, 0., 9.6e+02, 0., 1.2e+03, 5.4e+02, 0., 0., 1. ]
dist_02: !!opencv-matrix
  rows: 1
  cols: 5
  dt: d
  data: [ 0., 0., 0., 0., 0. ]
