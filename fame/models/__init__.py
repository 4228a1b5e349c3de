"""The FAME policy: encoders, factor adapters and their gate, the 1-D U-Net and the diffusion policy."""
