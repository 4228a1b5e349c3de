"""FAME: factor-aware adapters with a mixture-of-experts gate over a frozen encoder, feeding a diffusion policy."""

__version__ = "0.1.0"
