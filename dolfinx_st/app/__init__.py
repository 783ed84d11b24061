"""Applications: the paper's cases, background meshes, convergence studies and the CLI."""
