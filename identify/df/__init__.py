"""Describing functions: the closed-loop DF of Lur'e loops, numerical and measured DFs,
prediction on a plan, the dropout equations."""
