"""Built-in dataset parsers: one module per format, each with a ``register(registry)`` function."""
