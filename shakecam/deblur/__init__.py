"""Learned deblurring of AprilTag crops (issue 3): dataset, Ghost-DeblurGAN-style model, training."""
