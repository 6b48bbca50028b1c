"""flamecli's built-in plugins, installed as ``flamecli_plugins`` and registered through
entry points in flamecli's own pyproject.toml, exactly as a third-party plugin would be."""
