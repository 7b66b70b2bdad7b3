"""Pipelines: training, reconstruction and evaluation, composed from recon/ and nets/."""
