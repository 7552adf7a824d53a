# Table of contents: the chapters in reading order.
format: jb-book
root: book/intro
options:
  numbered: true
chapters:
  - file: book/01_environments
  - file: book/02_grid_sensors
  - file: book/03_cameras
