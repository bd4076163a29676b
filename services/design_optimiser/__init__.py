"""Design optimiser service: the Gaussian-mixture outer loop, allocation and pruning."""
