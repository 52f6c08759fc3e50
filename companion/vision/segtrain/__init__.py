"""Training of the `cnn` segmenter: the real-photograph splits, augmentation, the torch network, the loop."""
