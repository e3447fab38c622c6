"""Official checkpoints (safetensors / .pt / Hugging Face folders) -> parameters; orbax save/load."""
