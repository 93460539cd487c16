"""Software-in-the-loop: a light car simulator with an RGB-D camera, tracks, an expert
driver, and the harness that drives the real runtime through the real bridge code."""
