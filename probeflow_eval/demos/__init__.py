"""Demonstrations: scripted experts, collecting them into a dataset, the dataset format, and training a reference
policy on it.
"""
