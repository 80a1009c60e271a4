"""Monocular depth for RGB-only frames (optional extra `depth`)."""
