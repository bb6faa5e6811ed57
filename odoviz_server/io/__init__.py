"""File reading and writing helpers: text tables, .npy files, atomic writes, folder searches."""
