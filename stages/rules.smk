# One rule per stage. Inputs and outputs are zarr stores (folders) named per the contract in
# stages/README.md; parameters come from config.yaml through params:, so changing one reruns
# exactly the stages that depend on it.


rule ingest:
    input:
        archive=archive_path,
    output:
        store=directory(work("ingest")),
    log:
        log_of("ingest"),
    benchmark:
        bench_of("ingest")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    script:
        "ingest.py"


rule calibrate:
    input:
        ingest=work("ingest"),
        decode=work("decode"),
    output:
        store=directory(work("calibrate")),
        yml=f"{RESULTS}/{{name}}/calibration.yml",
    log:
        log_of("calibrate"),
    benchmark:
        bench_of("calibrate")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("calibrate"),
    script:
        "calibrate.py"


rule decode:
    input:
        ingest=work("ingest"),
    output:
        store=directory(work("decode")),
    log:
        log_of("decode"),
    benchmark:
        bench_of("decode")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("decode"),
    script:
        "decode.py"


rule rectify:
    input:
        decode=work("decode"),
        calibrate=work("calibrate"),
        ingest=work("ingest"),
    output:
        store=directory(work("rectify")),
    log:
        log_of("rectify"),
    benchmark:
        bench_of("rectify")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        mode=config["mode"],
    script:
        "rectify.py"


rule match_coarse:
    input:
        rectify=work("rectify"),
        calibrate=work("calibrate"),
    output:
        store=directory(work("match_coarse")),
    log:
        log_of("match_coarse"),
    benchmark:
        bench_of("match_coarse")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("match"),
    script:
        "match_coarse.py"


rule match_fine:
    input:
        rectify=work("rectify"),
        coarse=work("match_coarse"),
    output:
        store=directory(work("match_fine")),
    log:
        log_of("match_fine"),
    benchmark:
        bench_of("match_fine")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("match"),
        mode=config["mode"],
    script:
        "match_fine.py"


rule fill:
    input:
        fine=work("match_fine"),
        rectify=work("rectify"),
    output:
        store=directory(work("fill")),
    log:
        log_of("fill"),
    benchmark:
        bench_of("fill")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("fill"),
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
    log:
        log_of("triangulate"),
    benchmark:
        bench_of("triangulate")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("triangulate"),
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
    log:
        log_of("merge"),
    benchmark:
        bench_of("merge")
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        cfg=section("merge"),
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
    log:
        log_of("report"),
    conda:
        "envs/slscan.yaml"
    resources:
        **DASK,
    params:
        archive=archive_path,
    script:
        "report.py"
