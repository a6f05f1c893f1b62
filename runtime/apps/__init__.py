"""The torch-free applications on top of the runtime: one module per command-line tool."""
