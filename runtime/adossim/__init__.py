"""ADOS-Sim (thesis chapter 4): the ADOS Module 1 items and algorithm, DB-MMS feature vectors, the
data-driven classes, and the graph-based selection of compatible behaviours (GBS).

Imports only `runtime.core`.
"""
