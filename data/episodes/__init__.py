"""The committed episode sets, installed as package data: see tsgm/env/episodes.py."""
