train:
  loss: xentropy
  max_epochs: 150
  lr: 0.0005
  momentum: 0.9
  lr_decay: 0.99
  w_decay: 0.0001
  batch_size: 4
  epsilon_w: 0.02
backbone:
  name: squeezesegV2
  input_depth:
    range: true
    xyz: true
    remission: false
  dropout: 0.01
  OS: 16
decoder:
  name: squeezesegV2
  dropout: 0.01
head:
  name: segmentation
  dropout: 0.01
post:
  CRF:
    use: false
  KNN:
    use: false
dataset:
  sensor:
    name: pcpnet_ros
    type: spherical
    fov_up: 3.0
    fov_down: -25.0
    img_prop:
      width: 2048
      height: 64
    img_means:
    - 12.12
    - 10.88
    - 0.23
    - -1.04
    - 0.21
    img_stds:
    - 12.32
    - 11.47
    - 6.91
    - 0.86
    - 0.16
