"""The scenarios shipped with bpe-mav, installed as the package bpe_mav.configs (see bpe_mav/config.py)."""
