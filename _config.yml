# Jupyter Book 1 configuration for hevbook.
# Build:  jupyter-book build --all -W -n --keep-going .
# Every chapter is executed on every build; sizes come from $HEVBOOK_PROFILE (default: book).

title: "hevbook: the Herd's Eye View, rebuilt"
author: hevbook contributors
copyright: "2026"
logo: ""

# Only the pages named in _toc.yml are part of the book.
only_build_toc_files: true
exclude_patterns:
  - _build
  - .venv
  - "venv*"
  - .git
  - .ci
  - .pytest_cache
  - hevbook
  - tests
  - results
  - runs
  - "**.ipynb_checkpoints"
  - README.md

#######################################################################################
# Execution: always run every notebook from scratch; any error stops the build.
execute:
  execute_notebooks: force
  allow_errors: false
  raise_on_error: true
  show_tb: true
  timeout: 600
  # A cell writing to stderr (a Python warning, a traceback, a stray progress bar) becomes a
  # Sphinx warning, so `-W` turns it into a failed build.
  stderr_output: warn

#######################################################################################
parse:
  myst_enable_extensions:
    - colon_fence
    - dollarmath
    - amsmath
    - deflist
    - substitution
  myst_substitutions:
    version: "0.1.0"

#######################################################################################
# Citations
bibtex_bibfiles:
  - book/references.bib

#######################################################################################
# HTML: a static book, no launch buttons, no repository buttons.
html:
  use_edit_page_button: false
  use_repository_button: false
  use_issues_button: false
  use_multitoc_numbering: true
  home_page_in_navbar: true
  extra_footer: ""
  comments:
    hypothesis: false
    utterances: false

launch_buttons:
  notebook_interface: classic
  binderhub_url: ""
  jupyterhub_url: ""
  colab_url: ""
  deepnote_url: ""
  thebe: false

repository:
  url: ""
  path_to_book: ""
  branch: main

latex:
  latex_engine: xelatex

#######################################################################################
sphinx:
  # The API reference (book/api) is generated from the docstrings: autodoc reads them,
  # napoleon reads their Google-style Args/Returns/Raises sections, autosummary lists the names.
  extra_extensions:
    - sphinx.ext.autodoc
    - sphinx.ext.autosummary
    - sphinx.ext.napoleon
    # MathJax 3.2.2's files, copied into _static/mathjax (see mathjax_path below)
    - sphinx-mathjax-offline
  # hevbook_autodoc: how data and attribute docstrings reach napoleon (see its docstring).
  local_extensions:
    hevbook_autodoc: book/api/_ext
    # hevbook_offline: no thebe scripts while thebe is off, no Font Awesome CDN link in the
    # animations' outputs: the pages load nothing from outside the book (see its docstring)
    hevbook_offline: book/api/_ext
  # `config:` below is merged into jupyter-book's settings, not put over them, so that
  # html_context adds to what jupyter-book derives from this file.
  recursive_update: true
  config:
    numfig: true
    # pydata-sphinx-theme's light/dark mode when the reader has chosen none (a template
    # variable, so html_context): without it the theme logs "Got invalid theme mode: ." (a
    # console error) on a reader's first visit.
    html_context:
      default_mode: auto
    # Markdown printed by code cells (IPython's Markdown) is parsed as MyST, like the pages:
    # its pipe tables become tables and its $...$ becomes math. myst-nb's default,
    # commonmark, has no tables and showed them as runs of `| ... |---|` text.
    nb_render_markdown_format: myst
    # MathJax 3 is served from the book itself (_static/mathjax, copied at the end of the build
    # by the sphinx-mathjax-offline package, which sets the same path), so the mathematics is
    # typeset with no network, as when a reader opens _build/html/index.html.
    mathjax_path: mathjax/tex-chtml.js
    # In-text citations read "[Nash et al., 2023]"; {cite:t} reads "Nash et al. [2023]".
    bibtex_reference_style: author_year
    # Cross-references must resolve: with `-n` every unresolved reference is a warning.
    nitpicky: true
    # -- API reference ------------------------------------------------------------------
    autodoc_member_order: bysource
    autodoc_default_options:
      show-inheritance: true
    # Types go into the argument descriptions, and only for arguments the docstring names.
    autodoc_typehints: description
    autodoc_typehints_description_target: documented_params
    autodoc_class_signature: mixed
    # Summary tables only: no generated stub pages (only the pages in _toc.yml are built).
    autosummary_generate: false
    napoleon_google_docstring: true
    napoleon_numpy_docstring: false
    napoleon_use_rtype: false
    # No intersphinx offline: references to types of other packages cannot resolve, so they
    # are ignored by package, never one by one in our own names.
    nitpick_ignore_regex:
      # numpy arrays, generators and dtypes in type hints
      - [py:.*, "(numpy|np)(\\..*)?"]
      # torch.utils.data.Dataset / Sampler (base classes of the dataset and its sampler)
      - [py:.*, "torch(\\..*)?"]
      # gymnasium.spaces.Space and its subclasses (action and observation spaces)
      - [py:.*, "(gymnasium|spaces)(\\..*)?"]
      # pymunk.Body / Shape / Space (the physics world's handles)
      - [py:.*, "pymunk(\\..*)?"]
      # pettingzoo.utils.env.ParallelEnv (base class of every env)
      - [py:.*, "pettingzoo(\\..*)?"]
      # stable_baselines3's VecEnv and BaseFeaturesExtractor (bases of the SB3 adapter)
      - [py:.*, "stable_baselines3(\\..*)?"]
      # pathlib.Path in type hints
      - [py:.*, "pathlib(\\..*)?"]
