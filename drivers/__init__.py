"""Device drivers: bytes in, typed and timestamped samples out. They know nothing of the model."""
