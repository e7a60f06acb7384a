# Strided 3x3 conv blocks and global average pooling (a2maml.models.encoders.SmallCNN).
backbone: small_cnn
widths: [16, 32, 64]
