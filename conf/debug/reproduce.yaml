# make reproduce: selects conf/preset/<stage>/reproduce.yaml (the pipeline's; its stages run at cpu)
