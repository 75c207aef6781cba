"""What every algorithm of the package shares: the offline SAC base, its buffer, policy, ensemble and precision."""
