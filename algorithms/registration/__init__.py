"""Multimodal registration of the preoperative liver model (thesis chapter 5)."""
