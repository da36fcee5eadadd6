"""Prompt templates for the LLM committee (package data)."""
