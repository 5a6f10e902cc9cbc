"""The six methods, their evaluation, the report and its figures, GIFs and the shipped policies."""
