"""The speed model: network, model file, batched inference (torch, CPU) and training."""
