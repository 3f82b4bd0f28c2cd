# Table of contents of the companion book (Jupyter Book 1.x, built from the repository root).
format: jb-book
root: book/intro
parts:
  - caption: The method
    chapters:
      - file: book/api
