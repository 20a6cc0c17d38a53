"""Presenting results: the self-contained HTML report, its figures and the terminal leaderboard."""
