"""Scan sources: the procedural head, ICT-FaceKit, a user folder, and the simulated scanner."""
