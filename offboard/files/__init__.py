"""The files a user names: the one reader of user files and its error shape (KeyedFileError),
the one TOML writer, the gains-file validator and the QGroundControl .params writer / reader.
Standard library only: the bottom layer (docs/ARCHITECTURE.md).
"""
