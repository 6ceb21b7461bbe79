"""Importers (one module per source), the sample builder, the dataset and its cache."""
