# torchvision's ResNet-18 (512-d); widths fixed by the architecture.
backbone: resnet18
weights_path: null   # a local torchvision state_dict file for ImageNet weights (never downloaded)
