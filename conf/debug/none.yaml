# no debug preset (the default)
