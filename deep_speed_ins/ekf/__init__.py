"""The strapdown error-state EKF: configuration, state layout, filter, numba kernels, fix-point smoother."""
