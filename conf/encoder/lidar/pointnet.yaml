# Shared MLP and masked max-pool over the returns (a2maml.models.encoders.PointNet): a vector f, u.
backbone: pointnet
ego_frame: true      # returns moved into the ego frame with the pose before encoding (docs/method.md)
point_scale: 50.0    # metres -> network units
widths: [32, 64, 128]
max_points: 256      # returns kept per cloud (obstacles first, see encoders.prioritised_subsample)
ground_z: -1.3       # metres in the sensor frame: returns below count as ground (null = no priority)
