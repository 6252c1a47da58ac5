"""The `nao-session` command line: every command's parser and entry point, nothing else. The top
layer: it may import any other; nothing imports it.
"""
