# Spatial LiDAR encoder (docs/method.md "Spatial fusion"): returns in the ego frame
# rasterised on one ego-centred grid covering the three scenarios' hazard zones (hazards 18-96 m
# ahead, up to 44 m to the side on brake frames) and encoded by a small CNN into f and u maps.
backbone: bev
ego_frame: true                        # needed: the grid is in the ego frame
point_scale: 50.0                      # metres -> network units
ground_z: -1.3                         # metres in the sensor frame: returns below count as ground
extent: [-16.0, 112.0, -48.0, 48.0]    # x_min, x_max (forward), y_min, y_max (left), metres
cell: 2.0                              # metres per raster cell (64 x 48 cells)
widths: [16, 32, 32]                   # CNN widths
strides: [1, 2, 2]                     # stride per layer: 16 x 12 map cells of 8 m
channels: 8                            # C of the f and u maps (8 x 16 x 12 values each)
