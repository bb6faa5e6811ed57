"""The trajectory model: poses, frames, rotations, interpolation, parsers' base class, the store."""
