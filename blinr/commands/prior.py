"""``blinr prior``: train the generative car prior, sample from it, write procedural car datasets."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("prior", help="generative car prior: train / sample / dataset")
    sub = p.add_subparsers(dest="prior_command", metavar="SUBCOMMAND")

    t = sub.add_parser("train", help="train G on procedural cars (resumable: rerun the same command)")
    t.add_argument("--out", default="runs/prior_train", help="run folder: data cache, checkpoint.pt, train_log.jsonl, prior.pt")
    t.add_argument("--weights-out", default=None, help="where to write the final weights (default OUT/prior.pt)")
    t.add_argument("--recipe", choices=("shipped", "materials"), default="shipped",
                   help="shipped: the shipped prior (prior.pt); materials: the materials prior (prior_materials.pt), "
                        "fine-tuned from --base (docs in blinr/prior/MODEL_CARD.md)")
    t.add_argument("--base", default=None, help="with --recipe materials: the weights it starts from (default: shipped)")
    t.add_argument("--n-train", type=int, default=None, help="number of procedural training cars (default 4000)")
    t.add_argument("--steps", type=int, default=None, help="optimisation steps (default: shipped 4000, materials 12000)")
    t.add_argument("--batch", type=int, default=None, help="cars per step (default 48)")
    t.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 2e-3)")
    t.add_argument("--seed", type=int, default=0, help="seed of the training cars and the initialisation")
    t.add_argument("--max-minutes", type=float, default=None, help="stop (and save) after this many minutes of training")
    t.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 is fastest on a shared 2-core CPU)")
    t.add_argument("--ckpt-every", type=int, default=500, help="write OUT/checkpoint.pt every N steps (a rerun resumes there)")
    t.add_argument("--no-resume", action="store_true", help="ignore an existing checkpoint")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--overwrite", action="store_true", help="replace an existing --weights-out file")
    t.set_defaults(func=_train)

    s = sub.add_parser("sample", help="render a grid of random samples and an interpolation strip with diffrender")
    s.add_argument("--n", type=int, default=16, help="number of random cars in the grid")
    s.add_argument("--out", default="samples.png", help="PNG of the sample grid")
    s.add_argument("--interp-out", default=None,
                   help="PNG of the interpolation strip (default: OUT with _interp before the suffix, e.g. samples_interp.png)")
    s.add_argument("--steps", type=int, default=8, help="frames of the interpolation strip")
    s.add_argument("--seed", type=int, default=0, help="seed of the random latents")
    s.add_argument("--psi", type=float, default=0.7, help="truncation")
    s.add_argument("--size", type=int, default=192, help="tile size in pixels")
    s.add_argument("--weights", default=None, help="weights file (default: the shipped prior)")
    s.add_argument("--overwrite", action="store_true", help="replace existing output PNGs")
    s.set_defaults(func=_sample)

    d = sub.add_parser("dataset", help="write N procedural cars (GLB with vertex colours + parameters JSON)")
    d.add_argument("--n", type=int, required=True, help="number of cars to write")
    d.add_argument("--seed", type=int, default=0, help="first seed; car i uses seed + i")
    d.add_argument("--out", required=True, help="output folder")
    d.add_argument("--resolution", type=float, default=0.03, help="marching-cubes cell size (metres)")
    d.add_argument("--normalised", action="store_true", help="write meshes in the normalised frame instead of metres")
    d.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    d.set_defaults(func=_dataset)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _train(args) -> int:
    from blinr.io import check_new_output
    from blinr.prior.train import TrainConfig, check_same_config, load_checkpoint, train

    out = Path(args.out)
    weights_out = Path(args.weights_out) if args.weights_out else out / "prior.pt"
    given = {k: getattr(args, k) for k in ("n_train", "steps", "batch", "lr") if getattr(args, k) is not None}
    if args.recipe == "materials":
        from blinr.prior.generator import WEIGHTS_PATH
        from blinr.prior.train_materials import MaterialTrainConfig, _sha256, train_materials

        cfg = MaterialTrainConfig(**given, seed=args.seed, threads=args.threads, ckpt_every=args.ckpt_every,
                                  base_sha256=_sha256(Path(args.base) if args.base else WEIGHTS_PATH))
    else:
        cfg = TrainConfig(**given, seed=args.seed, threads=args.threads, ckpt_every=args.ckpt_every)
    ckpt = out / "checkpoint.pt"
    if weights_out.exists() and not args.overwrite and ckpt.is_file() and not args.no_resume:
        ck = load_checkpoint(ckpt)
        check_same_config(ckpt, ck, cfg)
        if ck["step"] >= cfg.steps:  # this training finished: a rerun recomputes nothing
            print(json.dumps({"weights": str(weights_out), "steps_done": int(ck["step"]), "already_trained": True}))
            return 0
    check_new_output(weights_out, args.overwrite)
    if args.recipe == "materials":
        G = train_materials(out, cfg, resume=not args.no_resume, progress=not args.no_progress, weights_out=weights_out,
                            base=args.base, max_minutes=args.max_minutes)
    else:
        G = train(
            out, cfg, resume=not args.no_resume, progress=not args.no_progress, weights_out=weights_out,
            max_minutes=args.max_minutes
        )
    print(json.dumps({"weights": str(weights_out), **{k: G.meta[k] for k in ("steps_done", "train_minutes")}}))
    return 0


def _dataset(args) -> int:
    import trimesh
    from tqdm import tqdm

    from blinr.io import atomic_write_bytes, atomic_write_json, check_new_output
    from blinr.prior.procedural import dataset_record, generate_car

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    index = check_new_output(out / "cars.json", args.overwrite)
    records = []
    for i in tqdm(range(args.n), desc="procedural cars", file=sys.stderr):
        seed = args.seed + i
        car = generate_car(seed, resolution=args.resolution)
        name = f"car_{seed:08d}"
        mesh = car.normalised_mesh() if args.normalised else car.mesh
        glb = check_new_output(out / f"{name}.glb", args.overwrite)
        colours = (mesh.vertex_colors * 255).round().astype("uint8")
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False)
        atomic_write_bytes(glb, tm.export(file_type="glb"))
        rec = dataset_record(car)
        rec.update(mesh=glb.name, frame="normalised" if args.normalised else "metres")
        atomic_write_json(check_new_output(out / f"{name}.json", args.overwrite), rec, indent=1)
        records.append(rec)
    atomic_write_json(index, {"n": args.n, "first_seed": args.seed, "cars": records}, indent=1)
    print(json.dumps({"out": str(out), "n": args.n}))
    return 0


def _sample(args) -> int:
    from blinr.prior.render import sample_command

    return sample_command(args)
