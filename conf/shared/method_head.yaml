# The prediction head every method shares (a2maml.methods.base.MethodConfig), merged into each
# conf/method/*.yaml by its defaults list (`/shared/method_head@_here_`); a method file states
# only what differs (fusion_dim: the width of what the method hands the head).
head_hidden: 128           # three-layer MLP head
head_dropout: 0.0
head_ego_speed: true       # ego speed into the head, shared by every method (docs/method.md)
bytes_per_value: 4         # float32 on the wire
hazard_weight: 0.0         # auxiliary loss: each source's feature predicts whether its sensor hits the hazard (off; docs/method.md)
hazard_map_weight: 1.0     # its dense form: each LiDAR f map predicts the cells of its returns off the hazard (on; simulator data only; docs/method.md)
