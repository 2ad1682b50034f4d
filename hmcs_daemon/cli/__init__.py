"""The ``hmcs`` command: thin ``main()``s over the library, one module per subcommand."""
