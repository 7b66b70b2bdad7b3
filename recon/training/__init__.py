"""Training data: snippets of frames as typed samples and batches, with the reference augmentation."""
