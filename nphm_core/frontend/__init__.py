"""The front half: frontal render, 2D landmarks, back-projection, rigid alignment."""
