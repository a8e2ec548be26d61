"""Physics on DART: the character, its controllers and their tasks; the only package that imports dartpy."""
