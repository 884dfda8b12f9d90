"""Small utilities every layer shares: content hashes, library versions, the output lock, parent-death watching, text.

Modules: hashing (content hashes of files and arrays), versions (the library versions a report records), output_lock
(one process per output directory), parent_death (worker processes that exit with their parent), text (control
characters escaped for a terminal, commands quoted for a shell).

May import: advgym.wrappers.
"""
