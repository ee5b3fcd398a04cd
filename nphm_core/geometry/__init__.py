"""Geometry operations, one concept per module."""
