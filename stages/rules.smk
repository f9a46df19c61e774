# One rule per stage. Inputs and outputs are zarr stores (folders) named per the contract in
# stages/README.md; parameters come from config.yaml through params:, so changing one reruns
# exactly the stages that depend on it.


rule ingest:
    input:
        archive=archive_path,
    output:
        store=directory(work("ingest")),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("ingest"),
    benchmark:
        bench_of("ingest")
    script:
        "ingest.py"


rule calibrate:
    input:
        ingest=work("ingest"),
        decode=work("decode"),
    output:
        store=directory(work("calibrate")),
        yml=f"{RESULTS}/{{name}}/calibration.yml",
    params:
        cfg=section("calibrate"),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("calibrate"),
    benchmark:
        bench_of("calibrate")
    script:
        "calibrate.py"


rule decode:
    input:
        ingest=work("ingest"),
    output:
        store=directory(work("decode")),
    params:
        cfg=section("decode"),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("decode"),
    benchmark:
        bench_of("decode")
    script:
        "decode.py"


rule rectify:
    input:
        decode=work("decode"),
        calibrate=work("calibrate"),
        ingest=work("ingest"),
    output:
        store=directory(work("rectify")),
    params:
        mode=config["mode"],
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("rectify"),
    benchmark:
        bench_of("rectify")
    script:
        "rectify.py"


rule match_coarse:
    input:
        rectify=work("rectify"),
        calibrate=work("calibrate"),
    output:
        store=directory(work("match_coarse")),
    params:
        cfg=section("match"),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("match_coarse"),
    benchmark:
        bench_of("match_coarse")
    script:
        "match_coarse.py"


rule match_fine:
    input:
        rectify=work("rectify"),
        coarse=work("match_coarse"),
    output:
        store=directory(work("match_fine")),
    params:
        cfg=section("match"),
        mode=config["mode"],
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("match_fine"),
    benchmark:
        bench_of("match_fine")
    script:
        "match_fine.py"


rule fill:
    input:
        fine=work("match_fine"),
        rectify=work("rectify"),
    output:
        store=directory(work("fill")),
    params:
        cfg=section("fill"),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("fill"),
    benchmark:
        bench_of("fill")
    script:
        "fill.py"


rule triangulate:
    input:
        fill=work("fill"),
        fine=work("match_fine"),
        rectify=work("rectify"),
        calibrate=work("calibrate"),
    output:
        store=directory(work("triangulate")),
        clouds=directory(f"{RESULTS}/{{name}}/clouds"),
    params:
        cfg=section("triangulate"),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("triangulate"),
    benchmark:
        bench_of("triangulate")
    script:
        "triangulate.py"


rule merge:
    input:
        triangulate=work("triangulate"),
        clouds=f"{RESULTS}/{{name}}/clouds",
        ingest=work("ingest"),
    output:
        store=directory(work("merge")),
        cloud=f"{RESULTS}/{{name}}/merged.ply",
        mesh=f"{RESULTS}/{{name}}/merged_mesh.ply",
        poses=f"{RESULTS}/{{name}}/poses.yaml",
    params:
        cfg=section("merge"),
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("merge"),
    benchmark:
        bench_of("merge")
    script:
        "merge.py"


rule report:
    input:
        ingest=work("ingest"),
        calibrate=work("calibrate"),
        decode=work("decode"),
        rectify=work("rectify"),
        fine=work("match_fine"),
        fill=work("fill"),
        triangulate=work("triangulate"),
        merge=work("merge"),
    output:
        html=f"{RESULTS}/{{name}}/report/index.html",
    params:
        archive=archive_path,
    resources:
        **DASK,
    conda:
        "envs/slscan.yaml"
    log:
        log_of("report"),
    script:
        "report.py"
