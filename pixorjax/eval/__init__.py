"""Evaluation: scoring of ray classifiers (Tables 4-5, :mod:`.scoring`), of networks (Tables
2-3, :mod:`.networks`), reports and tables, codec comparison and timing."""
