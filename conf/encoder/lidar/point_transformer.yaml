# The Coopernaut point transformer (a2maml.models.encoders.PointTransformer): farthest point
# sampling, kNN grouping and vector attention, 2048 -> 512 -> 128 points.
backbone: point_transformer
ego_frame: true      # returns moved into the ego frame with the pose before encoding (docs/method.md)
point_scale: 50.0    # metres -> network units
widths: [32, 64, 128]
points: [512, 128]
k: 16
max_points: 2048     # returns kept per cloud (obstacles first, see encoders.prioritised_subsample)
ground_z: null       # no ground priority
