"""Thin command-line front ends; each parses arguments, calls the library and prints."""
