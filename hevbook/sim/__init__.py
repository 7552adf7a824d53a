"""The pymunk world shared by the environments."""
