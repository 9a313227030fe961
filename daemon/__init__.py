"""Sublayer."""
