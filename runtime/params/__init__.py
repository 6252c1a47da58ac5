"""Shipped model parameters (thesis tables 3.2 and 3.3)."""
