# Table of contents: the chapters in reading order, then the appendix and the API reference.
format: jb-book
root: book/intro
parts:
  - caption: Chapters
    numbered: true
    chapters:
      - file: book/01_environments
      - file: book/02_grid_sensors
      - file: book/03_cameras
      - file: book/04_learning_to_cooperate
      - file: book/05_perception
      - file: book/06_reproducing_the_tables
      - file: book/07_closing_the_loop
      - file: book/benchmarks
  # Appendix: what the paper leaves out and what hevbook chose, with the sources.
  - caption: Appendix
    chapters:
      - file: book/design_notes
  # API reference: generated from the package's docstrings (book/api).
  - caption: API reference
    chapters:
      - file: book/api/index
        sections:
          - file: book/api/envs
          - file: book/api/policies
          - file: book/api/sensors
          - file: book/api/render
          - file: book/api/data
          - file: book/api/marl
          - file: book/api/perception
          - file: book/api/experiments
          - file: book/api/utilities
