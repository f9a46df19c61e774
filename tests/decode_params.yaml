# the decode section of config.yaml, as the pipeline passes it (for stage runs outside snakemake)
n_sigma: 3.0
min_modulation: 0.2
shadow_snr: 4.0
band_rows: 256
