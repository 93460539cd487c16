"""Workstation side: the pilot architectures and behaviour-cloning training (torch)."""
