# Strided 3x3 conv blocks and global average pooling (a2maml.models.encoders.SmallCNN).
backbone: small_cnn
widths: [16, 32, 64]
u_stats: true     # u also reads each block's spatial mean and std (image texture per scale; false = u reads the pooled feature only; docs/method.md)
u_hidden: 0       # width of a hidden ReLU layer in u's head; 0 = linear (docs/method.md)
