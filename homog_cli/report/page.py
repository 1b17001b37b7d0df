"""The report page: one self-contained HTML file that opens from ``file://`` with no network,
its pictures in a folder beside it (``report.html`` -> ``report_files/``).

The rows travel as JSON inside the page and a small script draws one page of the table at a time
(100 rows), sorts by any column (worst first by default) and filters by verdict and by text, so
that 10 000 pairs stay usable; thumbnails load lazily. Charts are matplotlib SVG, inline.
"""

from __future__ import annotations

import html
import json
import math
import os
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from urllib.parse import quote

from .model import ReportData, sort_key
from .thumbnails import draw_pictures

#: Rows drawn per page of the table.
PAGE_ROWS = 100

#: In the pictures folder: the names of the pictures the last report wrote there.
PICTURES_LEDGER = ".homog-pictures.json"


def _charts(data: ReportData) -> str:
    """The success-rate curve and the error histogram (without truth: the error bounds'
    distribution and histogram, titled as such) as inline SVG on one log axis; a line saying why
    when matplotlib is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "<p class=note>Charts need matplotlib: <code>pip install 'homog[plot]'</code>.</p>"
    import io

    import numpy as np

    from matplotlib.ticker import MaxNLocator

    figs = []
    if data.truth:
        errs = np.array([r["error"] if r["error"] is not None else np.inf for r in data.rows], float)
        label, what = "mean corner error against the truth (px)", "failed pair{s}"
        curve = ("success rate", "fraction of pairs within")
    else:
        # Without truth there is no success to count: the curve is the bounds' distribution, titled so.
        errs = np.array([r["bound"] if r["bound"] is not None else np.inf for r in data.rows], float)
        label, what = "95% error bound (px)", "pair{s} without a bound"
        curve = ("error bounds", "fraction of pairs with a bound below")
    plt.rcParams["svg.hashsalt"] = "homog"  # the same page for the same results
    fin = errs[np.isfinite(errs) & (errs > 0)]
    if errs.size:
        # One log axis for both charts: errors span 0.01 px to hundreds.
        lo = min(max(fin.min(), 1e-3), 0.1) if fin.size else 0.1
        hi = max(fin.max(), 10.0) if fin.size else 10.0
        t = np.logspace(np.log10(lo), np.log10(hi), 201)
        fig, ax = plt.subplots(figsize=(4.2, 2.8), dpi=100)
        ax.plot(t, [(errs <= x).mean() for x in t], color="#1f5fa8")
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel(curve[1])
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        figs.append((curve[0], fig))
        fig, ax = plt.subplots(figsize=(4.2, 2.8), dpi=100)
        if fin.size:
            ax.hist(fin, bins=np.logspace(np.log10(lo), np.log10(hi) + 1e-9, 25), color="#1f5fa8")
        ax.set_xscale("log")
        ax.set_xlim(lo, hi)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # pairs are counted in whole numbers
        ax.set_xlabel(label)
        ax.set_ylabel("pairs")
        n_none = int((~np.isfinite(errs)).sum())
        if n_none:
            ax.set_title(f"{n_none} {what.format(s='s' if n_none != 1 else '')} not shown", fontsize=9)
        figs.append(("histogram", fig))
    out = []
    for name, fig in figs:
        fig.tight_layout()
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata={"Date": None})
        plt.close(fig)
        svg = buf.getvalue()
        svg = svg[svg.index("<svg"):]  # drop the XML prolog: inline SVG
        svg = re.sub(r"<metadata>.*?</metadata>", "", svg, flags=re.S)  # RDF about the file, not the chart
        out.append(f'<figure role="img" aria-label="{name}">{svg}<figcaption>{html.escape(name)}</figcaption></figure>')
    return "".join(out)


def _header(data: ReportData) -> str:
    c = data.counts
    n = sum(c.values())
    parts = [f'<li class="ok">{c["ok"]} ok</li>', f'<li class="suspect">{c["suspect"]} suspect</li>',
             f'<li class="failed">{c["failed"]} failed</li>', f"<li>{n} pairs</li>"]
    if data.success:
        parts.append("<li>within " + ", ".join(f"{k}: {100 * v:.0f}%" for k, v in data.success.items()) + "</li>")
    if data.coverage and data.coverage["bounded"]:
        cv = data.coverage
        parts.append(f"<li>error bound held for {cv['covered']} of {cv['bounded']} "
                     f"({100 * cv['covered'] / cv['bounded']:.0f}%; it claims 95%)</li>")
    p = data.provenance
    made = []
    if p.get("versions"):
        made.append("made by homog " + ", ".join(map(html.escape, p["versions"])))
    if p.get("config_digests"):
        made.append("config " + ", ".join(map(html.escape, p["config_digests"])))
    if p.get("seed") is not None:
        made.append(f"seed {html.escape(str(p['seed']))}")
    if p.get("started"):
        made.append(f"started {html.escape(str(p['started']))}")
    if p.get("written"):
        made.append(f"results written {html.escape(str(p['written']))}")
    cfg = ""
    if p.get("config"):
        cfg = ("<details><summary>config</summary><pre>" + html.escape(json.dumps(p["config"], indent=1,
                                                                                   sort_keys=True)) + "</pre></details>")
    notes = "".join(f"<p class=note>{html.escape(x)}</p>" for x in data.notes)
    return (f"<ul class=counts>{''.join(parts)}</ul><p class=made>{'; '.join(made)}</p>{cfg}{notes}")


_CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:1.2em;color:#222}
h1{font-size:1.3em;margin:0 0 .4em}
ul.counts{list-style:none;padding:0;display:flex;flex-wrap:wrap;gap:.4em 1.2em;margin:.3em 0}
.ok{color:#16702e}.suspect{color:#9a6700}.failed{color:#b3261e}
.made,.note{color:#555;margin:.2em 0}
figure{display:inline-block;margin:.4em 1em .4em 0}figure svg{width:420px;height:auto}
figcaption{font-size:.85em;color:#555;text-align:center}
.controls{margin:.8em 0;display:flex;gap:1em;align-items:center;flex-wrap:wrap}
table{border-collapse:collapse;width:100%}
th,td{border-bottom:1px solid #ddd;padding:.25em .4em;text-align:left;vertical-align:top}
th button{font:inherit;font-weight:600;background:none;border:0;cursor:pointer;padding:0}
td.num{text-align:right;font-variant-numeric:tabular-nums}
td.reasons{max-width:28em;font-size:.9em;color:#444}
img.thumb{max-width:200px;max-height:150px;cursor:zoom-in;display:block}
.placeholder{width:200px;padding:1em;background:#f3f3f3;color:#666;font-size:.85em}
dialog{max-width:95vw;padding:.5em}dialog img{max-width:90vw;max-height:80vh;display:block}
"""

_SCRIPT = r"""
(function(){
const rows=JSON.parse(document.getElementById('data').textContent);
const PAGE=%(page)d;
const cols=%(cols)s;
let key='_rank', desc=false, verdict='all', text='', page=0;
const tbody=document.querySelector('#pairs tbody');
const info=document.getElementById('info');
function val(r,k){const v=r[k];return (v===null||v===undefined)?null:v;}
function cmp(a,b){
  if(key==='_rank'){return a._rank-b._rank;}
  let x=val(a,key), y=val(b,key);
  if(x===null&&y===null) return a._rank-b._rank;
  if(x===null) return 1; if(y===null) return -1;   /* no value last, either way */
  const c=(typeof x==='number')?(x-y):String(x).localeCompare(String(y));
  return desc?-c:c;
}
function shown(){
  const t=text.toLowerCase();
  return rows.filter(r=>(verdict==='all'||r.verdict===verdict)&&
    (!t||(r.id+' '+r.reasons+' '+r.detector+' '+r.a+' '+r.b).toLowerCase().includes(t))).sort(cmp);
}
function fmt(v,d){return (v===null||v===undefined)?'':(typeof v==='number'?v.toFixed(d):String(v));}
function cell(tr,v,cls){const td=document.createElement('td');td.textContent=v;if(cls)td.className=cls;tr.appendChild(td);return td;}
function draw(){
  const all=shown(); const pages=Math.max(1,Math.ceil(all.length/PAGE));
  page=Math.min(page,pages-1);
  tbody.replaceChildren();
  for(const r of all.slice(page*PAGE,(page+1)*PAGE)){
    const tr=document.createElement('tr'); tr.dataset.id=r.id; tr.className=r.verdict;
    const td=document.createElement('td');
    if(r.thumb){const img=document.createElement('img');img.className='thumb';img.loading='lazy';
      img.src=r.thumb;img.alt=(r.kind==='inputs'?'the two inputs of pair ':'overlay of pair ')+r.id;
      img.title=r.note;img.addEventListener('click',()=>openLarge(r));td.appendChild(img);}
    else{const d=document.createElement('div');d.className='placeholder';d.textContent='no picture: '+r.note;td.appendChild(d);}
    tr.appendChild(td);
    cell(tr,r.id); cell(tr,r.verdict,'v');
    cell(tr,fmt(r.error,3),'num'); cell(tr,fmt(r.bound,3),'num');
    cell(tr,(r.n_inliers===null||r.n_inliers===undefined)?'':r.n_inliers+' / '+r.n_matches,'num');
    cell(tr,r.detector); cell(tr,fmt(r.seconds,2),'num'); cell(tr,r.reasons,'reasons');
    tbody.appendChild(tr);
  }
  info.textContent=all.length+' of '+rows.length+' pairs; page '+(page+1)+' of '+pages;
  document.getElementById('prev').disabled=page===0;
  document.getElementById('next').disabled=page>=pages-1;
  for(const th of document.querySelectorAll('#pairs th[data-key]')){
    th.setAttribute('aria-sort',th.dataset.key===key?(desc?'descending':'ascending'):'none');}
}
function openLarge(r){
  const dlg=document.getElementById('large');
  const img=dlg.querySelector('img'); img.src=r.large; img.alt=(r.kind==='inputs'?'the two inputs of pair ':'overlay of pair ')+r.id+', large';
  dlg.querySelector('p').textContent=r.id+': '+r.verdict+(r.reasons?' ('+r.reasons+')':'')+'. '+r.note;
  dlg.showModal();
}
document.getElementById('large').addEventListener('click',e=>e.currentTarget.close());
for(const th of document.querySelectorAll('#pairs th[data-key]')){
  th.querySelector('button').addEventListener('click',()=>{
    const k=th.dataset.key;
    if(key===k){desc=!desc;}else{key=k;desc=cols[k]==='num';}  /* numbers: largest first */
    page=0; draw();});
}
document.getElementById('verdict').addEventListener('change',e=>{verdict=e.target.value;page=0;draw();});
document.getElementById('text').addEventListener('input',e=>{text=e.target.value;page=0;draw();});
document.getElementById('prev').addEventListener('click',()=>{page--;draw();});
document.getElementById('next').addEventListener('click',()=>{page++;draw();});
draw();
})();
"""

_COLUMNS = [("id", "pair", "text"), ("verdict", "verdict", "text"), ("error", "error (px)", "num"),
            ("bound", "bound (px)", "num"), ("n_inliers", "inliers / matches", "num"),
            ("detector", "detector", "text"), ("seconds", "time (s)", "num"), ("reasons", "reasons", "text")]


def _page(data: ReportData, rows_json: str) -> str:
    heads = "".join(f'<th scope=col data-key="{k}" aria-sort=none><button type=button>{html.escape(label)}'
                    f"</button></th>" for k, label, _ in _COLUMNS)
    script = _SCRIPT % {"page": PAGE_ROWS, "cols": json.dumps({k: kind for k, _, kind in _COLUMNS})}
    err_note = "" if data.truth else "<p class=note>No truth for these pairs: the error column is empty; " \
                                     "the bound is each result's own 95% claim.</p>"
    return f"""<!DOCTYPE html>
<html lang=en><head><meta charset=utf-8>
<meta name=viewport content="width=device-width, initial-scale=1">
<meta http-equiv="Content-Security-Policy" content="default-src 'none'; img-src 'self' file: data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'">
<title>{html.escape(data.title)}</title><style>{_CSS}</style></head>
<body>
<h1>{html.escape(data.title)}</h1>
{_header(data)}
<section class=charts>{_charts(data)}</section>
{err_note}
<div class=controls>
<label>verdict <select id=verdict><option value=all>all</option><option value=failed>failed</option>
<option value=suspect>suspect</option><option value=ok>ok</option></select></label>
<label>filter <input id=text type=search placeholder="id, reason, path"></label>
<button id=prev type=button>previous</button><button id=next type=button>next</button>
<span id=info aria-live=polite></span>
</div>
<table id=pairs><caption>Every pair, the worst first: click a column's header to sort by it, a picture to
open it larger.</caption>
<thead><tr><th scope=col>picture</th>{heads}</tr></thead><tbody></tbody></table>
<dialog id=large><img alt=""><p></p></dialog>
<script type="application/json" id=data>{rows_json}</script>
<script>{script}</script>
</body></html>
"""


def write_report(data: ReportData, path, *, workers: int | None = None, max_pixels: int = 100_000_000,
                 progress=None) -> dict:
    """Write the page to ``path`` and its pictures to ``<stem>_files/`` beside it; returns counts
    (``pairs``, ``pictures``, ``missing``, ``bytes``).

    Pictures are drawn on ``workers`` threads (OpenCV releases the GIL; default: the CPUs), each
    from its record's H (:func:`~homog_cli.report.thumbnails.draw_pictures`). Every file is
    written atomically; pictures of an earlier report that no row uses any more are removed.

    Raises
    ------
    InvalidInputError
        An output path that cannot be written.
    """
    from ..batch import sanitise_id
    from ..errors import InvalidInputError
    from ..io import atomic_write_bytes, atomic_write_text, check_output_file, is_sink, own_dir, read_json, remove_file

    path = Path(path)
    if str(path) == "-" or is_sink(path):
        raise InvalidInputError(f"{path}: the report is a page and a folder of pictures beside it; give a file name "
                                "(-o report.html)")
    check_output_file(path)
    folder_name = f"{path.stem}_files"
    folder = own_dir(path.parent / folder_name, "report's pictures")
    # The pictures an earlier report wrote here, by its own record: the only files ever deleted
    # (a browser's "save page, complete" makes such a folder too, full of other files).
    ledger = folder / PICTURES_LEDGER
    try:
        before = set(read_json(ledger).get("pictures", [])) if ledger.is_file() else set()
    except InvalidInputError:
        before = set()
    rows = sorted(data.rows, key=sort_key)

    def one(r):
        thumb, large, kind, note = draw_pictures(r, max_pixels)
        name = sanitise_id(str(r["id"]))
        out = {"kind": kind, "note": note, "thumb": None, "large": None, "bytes": 0}
        if thumb is not None:
            atomic_write_bytes(folder / f"{name}.jpg", thumb)
            atomic_write_bytes(folder / f"{name}.large.jpg", large)
            # Links are URLs: a name with %, # or ? (or a space) is quoted, or it opens another file.
            link = f"{quote(folder_name)}/{quote(name)}"
            out.update(thumb=f"{link}.jpg", large=f"{link}.large.jpg", file=f"{name}.jpg",
                       large_file=f"{name}.large.jpg", bytes=len(thumb) + len(large))
        if progress:
            progress(r)
        return out

    from .._workers import opencv_threads

    # The threads are the parallelism: OpenCV's own threads inside each call would only contend
    # (its count is restored after).
    with opencv_threads(1), ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        pictures = list(pool.map(one, rows))
    keep = {p["file"] for p in pictures if p["thumb"]} | {p["large_file"] for p in pictures if p["large"]}
    atomic_write_text(ledger, json.dumps({"pictures": sorted(keep)}, indent=0))
    for name in sorted(before - keep):
        if "/" not in name and name.endswith(".jpg") and not (folder / name).is_symlink():
            remove_file(folder / name)
    shown = []
    for rank, (r, p) in enumerate(zip(rows, pictures)):
        d = {k: v for k, v in r.items() if k not in ("H", "images", "overlay")}
        d.update(_rank=rank, thumb=p["thumb"], large=p["large"], kind=p["kind"], note=p["note"])
        shown.append({k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()})
    # Every "<" as \u003c: "</script>" would end the element and "<!--" would change how the
    # browser parses the rest of it; still the same JSON.
    rows_json = json.dumps(shown, sort_keys=True, separators=(",", ":")).replace("<", "\\u003c")
    text = _page(data, rows_json)
    atomic_write_text(path, text)
    return {"pairs": len(rows), "pictures": sum(p["thumb"] is not None for p in pictures),
            "missing": sum(p["thumb"] is None for p in pictures),
            "bytes": len(text.encode()) + sum(p["bytes"] for p in pictures)}
