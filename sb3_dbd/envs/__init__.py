"""Pixel DeepMind Control tasks with natural-video distractors."""
