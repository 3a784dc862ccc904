"""The speed model: network, model file, batched inference (numpy, CPU) and training
(torch)."""
