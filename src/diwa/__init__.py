"""diwa: offline fine-tuning of diffusion policies by PPO inside a learned world model."""
__version__ = "0.1.0"
