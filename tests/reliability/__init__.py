"""Reliability and security campaign (issue 8): fuzzing, fault injection, hostile files, numerics."""
