"""Built-in extensions, registered exactly as a lab's own plugin would be."""
