# the 2-core CPU preset (about 30 min a stage): selects conf/preset/<stage>/cpu.yaml
