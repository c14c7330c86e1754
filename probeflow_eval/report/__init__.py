"""Reports rebuilt from stored run directories: markdown, tables and plots, computing nothing."""
