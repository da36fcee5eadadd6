"""Integrations: tasai inside other tools - a bluesky-adaptive optimizer and the live web view.
"""
