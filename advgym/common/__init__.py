"""Small utilities every layer shares: hashes, versions, the output lock, parent-death watching, text and paths.

Modules: hashing (content hashes of files and arrays), versions (the library versions a report records), output_lock
(one process per output directory), parent_death (worker processes that exit with their parent), text (control
characters escaped for a terminal, commands quoted for a shell), paths (a path a data file names stays in its
directory, symlinks resolved).

May import: advgym.wrappers.
"""
