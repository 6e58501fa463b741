"""An evaluation as one page to open in a browser: ``OUT/report.html`` beside ``table1.md``.

The page needs no server and no network: it holds Table 1 and every other table of ``table1.md`` (the very
text, so the two never disagree: by view type, per sequence, poses, provenance), the paired comparisons of
the methods with their verdicts, the depth and mesh figures (relative links into ``figures/``) and a
small 3-D view (WebGL, written here, no library) of one fused surface against the ground truth coloured
by coverage, from ``meshes/``. :func:`write_html_report` makes it from an evaluation folder.

Paired comparisons: for each ordered pair of methods (A, B), the mean over test frames of A's Abs Rel
minus B's, on the frames both scored, with a 95 % percentile interval of a bootstrap that resamples whole
sequences (frames of a sequence are correlated); *A better* where the interval lies below 0, *B better*
where above, otherwise *not resolved*.
"""

from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path

import numpy as np

from colonorm.metrics import paired_bootstrap

POINTS = 40_000
"""At most this many points per surface in the 3-D view (an even subsample of the mesh's vertices)."""


# ----------------------------------------------------------------------------------------------
# Markdown (the subset table1.md uses) to HTML
# ----------------------------------------------------------------------------------------------


def _inline(text: str) -> str:
    t = html.escape(text, quote=False)
    t = re.sub(r"\*\*(.+?)\*\*", r"<strong>\1</strong>", t)
    t = re.sub(r"``(.+?)``|`([^`]+)`", lambda m: f"<code>{m.group(1) or m.group(2)}</code>", t)
    return re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r'<img alt="\1" src="\2">', t)


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def markdown_to_html(lines: list[str]) -> str:
    """Headings, pipe tables, bullet lists and paragraphs of ``lines`` as HTML (``table1.md``'s subset of Markdown)."""
    out, i = [], 0
    while i < len(lines):
        line = lines[i]
        if not line.strip():
            i += 1
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{min(level + 1, 6)}>{_inline(line[level:].strip())}</h{min(level + 1, 6)}>")
            i += 1
        elif line.lstrip().startswith("|"):
            rows = []
            while i < len(lines) and lines[i].lstrip().startswith("|"):
                rows.append(lines[i])
                i += 1
            body = [r for r in rows[1:] if not set(r.replace("|", "").strip()) <= set("-: ")]
            head = "".join(f"<th>{_inline(c)}</th>" for c in _cells(rows[0]))
            cells = "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in _cells(r)) + "</tr>" for r in body)
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{cells}</tbody></table>")
        elif line.lstrip().startswith("- "):
            items = []
            while i < len(lines) and lines[i].lstrip().startswith("- "):
                items.append(f"<li>{_inline(lines[i].lstrip()[2:])}</li>")
                i += 1
            out.append("<ul>" + "".join(items) + "</ul>")
        else:
            para = []
            while i < len(lines) and lines[i].strip() and not lines[i].startswith("#") and not lines[i].lstrip().startswith(("|", "- ")):
                para.append(lines[i])
                i += 1
            out.append(f"<p>{_inline(' '.join(para))}</p>")
    return "\n".join(out)


# ----------------------------------------------------------------------------------------------
# The numbers of the page
# ----------------------------------------------------------------------------------------------


def frame_abs_rel(results: dict, method: str) -> dict[tuple[str, int], float]:
    """``{(sequence, frame): Abs Rel}`` of every frame ``method`` scored (failed frames left out)."""
    out = {}
    for seq, r in results["methods"][method]["sequences"].items():
        for f in r.get("frames", []):
            d = f.get("depth") or {}
            if d.get("abs_rel") is not None and not f.get("failed"):
                out[(seq, int(f["frame"]))] = float(d["abs_rel"])
    return out


def pairwise(results: dict, n_boot: int = 2000, seed: int = 0) -> list[dict]:
    """Every ordered pair (A, B) of methods, A before B in the table: the mean paired difference in Abs Rel (A - B),
    its 95 % interval over sequences (bootstrap of whole sequences) and the verdict."""
    names = list(results["methods"])
    scores = {m: frame_abs_rel(results, m) for m in names}
    rng = np.random.default_rng(seed)
    rows = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            keys = sorted(set(scores[a]) & set(scores[b]))
            if not keys:
                continue
            diff = np.array([scores[a][k] - scores[b][k] for k in keys])
            seqs = sorted({k[0] for k in keys})
            _, (lo, hi) = paired_bootstrap(diff[None], np.array([k[0] for k in keys]), n_boot, rng)  # one "seed": the evaluation
            verdict = f"{a} better" if hi < 0 else f"{b} better" if lo > 0 else "not resolved"
            rows.append({"a": a, "b": b, "mean_diff": float(diff.mean()), "ci95": [lo, hi], "frames": len(keys),
                         "sequences": len(seqs), "verdict": verdict})
    return rows


def _points(path: Path, limit: int = POINTS) -> dict | None:
    """The vertices (and vertex colours) of a PLY mesh, evenly subsampled, as base64 float32 / uint8 for the viewer."""
    from colonorm.layout import DataError, read_mesh

    try:
        mesh = read_mesh(path)
    except DataError:
        return None
    v = np.asarray(mesh.vertices, dtype=np.float32)
    step = max(1, -(-len(v) // limit))
    v = v[::step]
    colours = getattr(mesh.visual, "vertex_colors", None)
    c = np.asarray(colours, dtype=np.uint8)[::step, :3] if colours is not None and len(colours) else None
    return {"positions": base64.b64encode(np.ascontiguousarray(v).tobytes()).decode(),
            "colours": base64.b64encode(np.ascontiguousarray(c).tobytes()).decode() if c is not None else None, "name": path.name}


def mesh_pair(folder: Path, methods: list[str] = ()) -> dict | None:
    """The first fused surface of the first of ``methods`` (the table's order) that has one, and its sequence's
    coverage-coloured ground truth, from ``meshes/``."""
    from colonorm.evaluate import folder_name  # the folder name evaluate gives a method

    order = {folder_name(m): i for i, m in enumerate(methods)}
    recons = sorted((folder / "meshes").glob("*/*_recon.ply"), key=lambda p: (order.get(p.parent.name, len(order)), str(p)))
    for recon in recons:
        cov = recon.with_name(recon.name.replace("_recon.ply", "_coverage.ply"))
        a, b = _points(recon), _points(cov) if cov.is_file() else None
        if a is not None:
            return {"method": recon.parent.name, "sequence": recon.name[: -len("_recon.ply")], "recon": a, "truth": b}
    return None


# ----------------------------------------------------------------------------------------------
# The page
# ----------------------------------------------------------------------------------------------

_STYLE = """body{font-family:system-ui,sans-serif;margin:24px auto;max-width:1200px;color:#222;padding:0 16px}
table{border-collapse:collapse;margin:8px 0 16px;font-size:13px}th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}code{background:#f4f4f4;padding:0 3px}
img{max-width:100%}.gallery img{max-width:380px;margin:4px;border:1px solid #ddd}#view{width:100%;height:480px;border:1px solid #ccc;cursor:grab}
.holds{color:#116611;font-weight:600}.legend span{display:inline-block;margin-right:14px}"""

_ERRORS = """window.addEventListener('error',function(e){var t=e.message||('cannot load '+((e.target&&(e.target.src||e.target.href))||'?'));
var b=document.documentElement;b.setAttribute('data-errors',(b.getAttribute('data-errors')||'')+t+'; ');},true);"""
"""Records every script error and every file the page could not load in ``<html data-errors=...>``, so a reader
(or a headless browser) sees at once that something on the page is broken."""

_VIEWER = """(function(){
const data=JSON.parse(document.getElementById('mesh-data').textContent);if(!data)return;
const canvas=document.getElementById('view');const gl=canvas.getContext('webgl');
if(!gl){canvas.replaceWith(Object.assign(document.createElement('p'),{textContent:'WebGL is not available in this browser.'}));return;}
function decode(b64,T){const s=atob(b64);const u=new Uint8Array(s.length);for(let i=0;i<s.length;i++)u[i]=s.charCodeAt(i);return new T(u.buffer);}
const layers=[];let lo=[1e9,1e9,1e9],hi=[-1e9,-1e9,-1e9];
for(const [key,rgb] of [['truth',[0.6,0.6,0.6]],['recon',[0.1,0.35,0.9]]]){const d=data[key];if(!d)continue;
 const p=decode(d.positions,Float32Array);const n=p.length/3;const c=new Float32Array(n*3);
 const col=d.colours&&key==='truth'?decode(d.colours,Uint8Array):null;
 for(let i=0;i<n;i++){for(let k=0;k<3;k++){c[3*i+k]=col?col[3*i+k]/255:rgb[k];lo[k]=Math.min(lo[k],p[3*i+k]);hi[k]=Math.max(hi[k],p[3*i+k]);}}
 const pb=gl.createBuffer();gl.bindBuffer(gl.ARRAY_BUFFER,pb);gl.bufferData(gl.ARRAY_BUFFER,p,gl.STATIC_DRAW);
 const cb=gl.createBuffer();gl.bindBuffer(gl.ARRAY_BUFFER,cb);gl.bufferData(gl.ARRAY_BUFFER,c,gl.STATIC_DRAW);
 layers.push({key,pb,cb,n,box:document.getElementById('show-'+key)});}
const centre=lo.map((v,k)=>(v+hi[k])/2);const radius=Math.max(...hi.map((v,k)=>v-lo[k]))/2||1;
function shader(type,src){const s=gl.createShader(type);gl.shaderSource(s,src);gl.compileShader(s);return s;}
const prog=gl.createProgram();
gl.attachShader(prog,shader(gl.VERTEX_SHADER,'attribute vec3 p;attribute vec3 c;uniform mat4 m;varying vec3 v;void main(){gl_Position=m*vec4(p,1.0);gl_PointSize=2.0;v=c;}'));
gl.attachShader(prog,shader(gl.FRAGMENT_SHADER,'precision mediump float;varying vec3 v;void main(){gl_FragColor=vec4(v,1.0);}'));
gl.linkProgram(prog);gl.useProgram(prog);
const aP=gl.getAttribLocation(prog,'p'),aC=gl.getAttribLocation(prog,'c'),uM=gl.getUniformLocation(prog,'m');
let yaw=0.6,pitch=0.3,zoom=1.0,drag=null;
function matrix(){const cy=Math.cos(yaw),sy=Math.sin(yaw),cp=Math.cos(pitch),sp=Math.sin(pitch);
 const s=zoom/radius,zs=0.5/radius,asp=canvas.clientWidth/canvas.clientHeight;const R=[cy,sy*sp,-sy*cp,0,0,cp,sp,0,sy,-cy*sp,cy*cp,0];
 const t=[0,1,2].map(k=>-(R[k]*centre[0]+R[4+k]*centre[1]+R[8+k]*centre[2]));
 return new Float32Array([R[0]*s/asp,R[1]*s,R[2]*zs,0,R[4]*s/asp,R[5]*s,R[6]*zs,0,R[8]*s/asp,R[9]*s,R[10]*zs,0,t[0]*s/asp,t[1]*s,t[2]*zs,1]);}
function draw(){canvas.width=canvas.clientWidth;canvas.height=canvas.clientHeight;gl.viewport(0,0,canvas.width,canvas.height);
 gl.clearColor(1,1,1,1);gl.clear(gl.COLOR_BUFFER_BIT|gl.DEPTH_BUFFER_BIT);gl.enable(gl.DEPTH_TEST);gl.uniformMatrix4fv(uM,false,matrix());
 for(const l of layers){if(l.box&&!l.box.checked)continue;gl.bindBuffer(gl.ARRAY_BUFFER,l.pb);gl.enableVertexAttribArray(aP);
  gl.vertexAttribPointer(aP,3,gl.FLOAT,false,0,0);gl.bindBuffer(gl.ARRAY_BUFFER,l.cb);gl.enableVertexAttribArray(aC);
  gl.vertexAttribPointer(aC,3,gl.FLOAT,false,0,0);gl.drawArrays(gl.POINTS,0,l.n);}}
canvas.addEventListener('mousedown',e=>{drag=[e.clientX,e.clientY];});window.addEventListener('mouseup',()=>{drag=null;});
window.addEventListener('mousemove',e=>{if(!drag)return;yaw+=(e.clientX-drag[0])*0.01;pitch+=(e.clientY-drag[1])*0.01;drag=[e.clientX,e.clientY];draw();});
canvas.addEventListener('wheel',e=>{e.preventDefault();zoom*=Math.exp(-e.deltaY*0.001);draw();},{passive:false});
for(const l of layers)if(l.box)l.box.addEventListener('change',draw);window.addEventListener('resize',draw);draw();})();"""


def _fmt(x, digits: int = 4) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def page(results: dict, table_md: list[str], figures: list[str], meshes: dict | None, comparisons: list[dict]) -> str:
    """The HTML text of the page."""
    first = next((i for i, line in enumerate(table_md) if line.startswith("## ")), len(table_md))  # Table 1 itself ends there
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>colonorm evaluation</title><style>{_STYLE}</style>"
             f"<script>{_ERRORS}</script></head><body>",
             markdown_to_html(table_md[:first])]
    if comparisons:
        parts.append("<h2>Paired comparisons (Abs Rel, A - B)</h2><p>Mean over the frames both methods scored; 95 % interval of a "
                     "bootstrap over whole test sequences.</p><table><thead><tr><th>A</th><th>B</th><th>frames (sequences)</th>"
                     "<th>A - B</th><th>95 % interval</th><th>verdict</th></tr></thead><tbody>")
        for c in comparisons:
            cls = " class='holds'" if c["verdict"] != "not resolved" else ""
            parts.append(f"<tr><td>{html.escape(c['a'])}</td><td>{html.escape(c['b'])}</td><td>{c['frames']} ({c['sequences']})</td>"
                         f"<td>{c['mean_diff']:+.4f}</td><td>[{c['ci95'][0]:+.4f}, {c['ci95'][1]:+.4f}]</td>"
                         f"<td{cls}>{html.escape(c['verdict'])}</td></tr>")
        parts.append("</tbody></table>")
    if meshes:
        parts.append(f"<h2>3-D view: {html.escape(meshes['method'])} on {html.escape(meshes['sequence'])}</h2>"
                     "<p class='legend'><span><input type='checkbox' id='show-recon' checked> fused surface (blue)</span>"
                     "<span><input type='checkbox' id='show-truth' checked> ground truth, by coverage (green: seen and "
                     "reconstructed, red: seen, missing, blue: never seen, orange: filled in, grey: outside)</span> "
                     "Drag to turn, wheel to zoom.</p><canvas id='view'></canvas>")
    mesh_json = json.dumps(meshes).replace("</", "<\\/")
    parts.append(f"<script type='application/json' id='mesh-data'>{mesh_json}</script><script>{_VIEWER}</script>")
    parts.append(markdown_to_html(table_md[first:]))
    if figures:
        parts.append("<h2>Figures</h2><div class='gallery'>" + "".join(
            f"<a href='{html.escape(f)}'><img src='{html.escape(f)}' alt='{html.escape(f)}' loading='lazy'></a>" for f in figures) + "</div>")
    parts.append("</body></html>")
    return "\n".join(parts)


def report_html(folder: Path, results: dict | None = None, table_md: list[str] | None = None) -> str:
    """The page of the evaluation folder ``folder``: its results.json and table1.md (or ``results`` and ``table_md``,
    what evaluate has just written there), figures/ and meshes/."""
    folder = Path(folder)
    results = json.loads((folder / "results.json").read_text()) if results is None else results
    if table_md is not None:
        table = table_md
    else:
        table = (folder / "table1.md").read_text().splitlines() if (folder / "table1.md").is_file() else []
    figures = sorted(str(p.relative_to(folder)) for p in (folder / "figures").glob("*/*.png"))
    return page(results, table, figures, mesh_pair(folder, list(results["methods"])), pairwise(results))


__all__ = ["markdown_to_html", "page", "pairwise", "report_html"]
