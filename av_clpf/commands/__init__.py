"""The CLI verbs of ``av-clpf``."""
