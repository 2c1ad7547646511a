"""What crosses process boundaries in the distributed system: key expressions, messages, sessions."""
