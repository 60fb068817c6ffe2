"""The stage configs (Hydra), installed as package data: see tsgm/config.py."""
