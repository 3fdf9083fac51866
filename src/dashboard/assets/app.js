// The DyCoT-RE dashboard page. Everything it shows that came from a run (LLM answers, code,
// diagnostics, model names, paths, config) is set as text (textContent, text nodes, SVG text),
// never parsed as markup; the page runs under a CSP that allows only this script.
'use strict';
(function () {
  const SVGNS = 'http://www.w3.org/2000/svg';
  const PALETTE = ['#1f77b4', '#ff7f0e', '#2ca02c', '#d62728', '#9467bd', '#8c564b', '#e377c2', '#17becf'];

  // ---- DOM helpers (text only) ----
  function el(tag, props, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(props || {})) {
      if (v === undefined || v === null || v === false) continue;
      if (k === 'class') e.className = v;
      else if (k === 'text') e.textContent = String(v);
      else if (k === 'on') for (const [ev, f] of Object.entries(v)) e.addEventListener(ev, f);
      else e.setAttribute(k, String(v));
    }
    for (const c of children) append(e, c);
    return e;
  }
  function append(parent, c) {
    if (c === undefined || c === null || c === false) return;
    if (Array.isArray(c)) c.forEach((x) => append(parent, x));
    else if (c instanceof Node) parent.appendChild(c);
    else parent.appendChild(document.createTextNode(String(c)));
  }
  function svg(tag, attrs, text) {
    const e = document.createElementNS(SVGNS, tag);
    for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, String(v));
    if (text !== undefined) e.textContent = String(text);
    return e;
  }
  function replace(node, ...children) {
    while (node.firstChild) node.removeChild(node.firstChild);
    append(node, children);
  }
  function fmt(v, d) {
    if (v === undefined || v === null || typeof v !== 'number' || !isFinite(v)) return '–';
    return v.toFixed(d === undefined ? 2 : d);
  }
  // Text of a value from a run: strings and numbers as they are, anything else (an object,
  // which could carry its own toString) as JSON, never by calling into it.
  function str(v) {
    if (v === undefined || v === null) return '';
    const t = typeof v;
    if (t === 'string') return v;
    if (t === 'number' || t === 'boolean') return String(v);
    try { return JSON.stringify(v) || ''; } catch (_) { return ''; }
  }
  function index(v) { return typeof v === 'number' && Number.isInteger(v) && v >= 0 ? v : null; }
  // Most points drawn per curve, iterations shown per run.
  const MAX_POINTS = 2000;
  const MAX_ITERATIONS_SHOWN = 200;
  function downsample(points) {
    if (points.length <= MAX_POINTS) return points;
    const step = points.length / MAX_POINTS, out = [];
    for (let i = 0; i < MAX_POINTS - 1; i++) out.push(points[Math.floor(i * step)]);
    out.push(points[points.length - 1]);
    return out;
  }
  function num(v) { return typeof v === 'number' && isFinite(v) ? v : null; }

  // ---- the model, folded from the events ----
  const runs = [];
  let summary = null;

  function run(r) {
    if (!runs[r]) {
      runs[r] = { r, events: 0, its: new Map(), waiting: null, finished: false, started: false,
                  details: new Map(), selected: null, dom: null, detailVersion: new Map() };
    }
    return runs[r];
  }
  function iteration(R, k) {
    if (!R.its.has(k)) {
      R.its.set(k, { k, temperature: null, mode: null, models: {}, cands: new Map(), ended: false,
                     best: null, bestFitness: null, entropy: null, confidence: null, seconds: null,
                     analysis: null, feedback: null, waiting: false, curveVersion: 0 });
    }
    return R.its.get(k);
  }
  function candidate(it, j) {
    if (!it.cands.has(j)) {
      it.cands.set(j, { j, state: 'generating', steps: 0, total: 0, fitness: null, error: null, repairs: 0, points: [], findings: [] });
    }
    return it.cands.get(j);
  }

  function apply(r, e) {
    const R = run(r);
    R.events += 1;
    const k = index(e.k);
    const j = index(e.candidate);
    // Events about an iteration need a valid k; anything else is ignored.
    if (typeof e.event !== 'string') return;
    if (k === null && e.event !== 'run_start' && e.event !== 'run_end') { dirty(r); return; }
    const it = k === null ? null : iteration(R, k);
    const c = it && j !== null ? candidate(it, j) : null;
    switch (e.event) {
      case 'run_start':
        R.started = true; R.finished = false;
        R.env = str(e.env); R.method = str(e.method); R.random = num(e.random_fitness);
        break;
      case 'run_end': R.finished = true; R.waiting = null; refreshState(); break;
      case 'iteration_start': it.temperature = num(e.temperature); it.mode = str(e.mode); break;
      case 'think': if (e.model) it.models.think = str(e.model); break;
      case 'candidate_stage': if (c) c.state = str(e.stage); break;
      case 'repair':
        if (c) { c.state = 'repairing'; c.error = str(e.error); c.repairs += 1; }
        if (e.model) it.models.repair = str(e.model);
        break;
      case 'fallback_structured': if (c) c.state = 'regenerating'; break;
      case 'fuzz_finding':
        if (c) c.findings.push({ kind: str(e.kind), cls: str(e.class), blocked: !!e.blocked });
        break;
      case 'candidate':
        if (c) { c.state = e.usable ? 'usable' : 'unusable'; if (!e.usable) c.error = str(e.status); }
        fetchIteration(r, k);
        break;
      case 'train_progress':
        if (c) {
          c.state = 'training';
          c.steps = num(e.steps) || c.steps;
          c.total = num(e.total) || c.total;
          if (e.point && typeof e.point === 'object' && num(e.point.fitness_mean) !== null) {
            c.points.push([num(e.point.steps) || 0, e.point.fitness_mean]);
            it.curveVersion += 1;
          }
        }
        break;
      case 'trained':
        if (c) {
          const failed = e.error !== null && e.error !== undefined;
          c.state = failed ? 'failed_in_training' : 'trained';
          c.fitness = num(e.fitness);
          if (failed) c.error = str(typeof e.error === 'object' && e.error.message !== undefined ? e.error.message : e.error);
        }
        fetchIteration(r, k);
        break;
      case 'training_failure_to_repair': if (c) { c.state = 'repairing'; c.points = []; it.curveVersion += 1; } break;
      case 'analysis':
        it.models.analysis = str(e.model);
        it.analysis = { model: str(e.model), error: e.error ? str(e.error) : null };
        break;
      case 'feedback_wait': R.waiting = k; it.waiting = true; refreshState(); break;
      case 'feedback':
        if (R.waiting === k) R.waiting = null;
        it.waiting = false;
        it.feedback = { note: e.note === null || e.note === undefined ? null : str(e.note), from: str(e.from) };
        refreshState();
        break;
      case 'iteration_end':
        it.ended = true;
        it.best = typeof e.best === 'number' ? e.best : null;
        it.bestFitness = num(e.best_fitness);
        it.entropy = num(e.entropy);
        it.confidence = num(e.confidence);
        it.seconds = num(e.seconds);
        fetchIteration(r, k);
        refreshState();
        break;
      default: break;
    }
    dirty(r);
  }

  // ---- fetching details ----
  const timers = new Map();
  function later(key, ms, f) {
    if (timers.has(key)) return;
    timers.set(key, setTimeout(() => { timers.delete(key); f(); }, ms));
  }
  // A fetch the server answered busy (503) or that failed on the way is asked again after a
  // growing pause (0.5 s doubling up to 8 s): a run waiting for a note sends no event that
  // would ask again, and the page must not stay stale until it does.
  const retries = new Map();
  function retryLater(key, f) {
    const n = (retries.get(key) || 0) + 1;
    retries.set(key, n);
    later(key + ':retry', Math.min(8000, 250 * 2 ** n), f);
  }
  // One fetch of an iteration in flight at once: events meanwhile ask for one more after it.
  const inFlight = new Map();
  function fetchIteration(r, k) {
    if (k === null) return;
    const key = 'it:' + r + ':' + k;
    if (inFlight.has(key)) { inFlight.set(key, true); return; }
    later(key, 250, async () => {
      if (inFlight.has(key)) { inFlight.set(key, true); return; }
      inFlight.set(key, false);
      let failed = false;
      try {
        const resp = await fetch('/api/runs/' + r + '/iterations/' + k);
        if (resp.ok) {
          const d = await resp.json();
          const R = run(r);
          R.details.set(k, d);
          R.detailVersion.set(k, (R.detailVersion.get(k) || 0) + 1);
          retries.delete(key);
          dirty(r);
        } else failed = resp.status === 503;
      } catch (_) { failed = true; }
      const again = inFlight.get(key);
      inFlight.delete(key);
      if (again) fetchIteration(r, k);
      else if (failed) retryLater(key, () => fetchIteration(r, k));
    });
  }
  function refreshState() {
    later('state', 300, async () => {
      let failed = false;
      try {
        const resp = await fetch('/state');
        if (resp.ok) {
          summary = await resp.json();
          retries.delete('state');
          renderCompare();
          summary.runs.forEach((_, r) => dirty(r));
        } else failed = resp.status === 503;
      } catch (_) { failed = true; }
      if (failed) retryLater('state', refreshState);
    });
  }

  // ---- rendering, batched ----
  const pending = new Set();
  let scheduled = false;
  function dirty(r) {
    pending.add(r);
    if (!scheduled) { scheduled = true; setTimeout(flush, 80); }
  }
  function flush() {
    scheduled = false;
    for (const r of pending) renderRun(r);
    pending.clear();
  }

  function stateBadge(state) {
    const shown = { failed_in_training: 'failed in training' }[state] || state;
    return el('span', { class: 'badge st-' + state, text: shown });
  }

  function lineChart(title, xLabel, series, opts) {
    const W = (opts && opts.width) || 520, H = (opts && opts.height) || 200;
    const m = { l: 48, r: 10, t: 22, b: 30 };
    series = series.map((s) => Object.assign({}, s, { points: downsample(s.points) }));
    let n = 0, x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const s of series) {
      for (const p of s.points) {
        n += 1;
        if (p[0] < x0) x0 = p[0];
        if (p[0] > x1) x1 = p[0];
        if (p[1] < y0) y0 = p[1];
        if (p[1] > y1) y1 = p[1];
      }
    }
    const root = svg('svg', { class: 'chart', viewBox: '0 0 ' + W + ' ' + H, width: W, height: H, role: 'img' });
    root.appendChild(svg('title', {}, title));
    root.appendChild(svg('text', { x: m.l, y: 14 }, title));
    if (n === 0) {
      root.appendChild(svg('text', { x: m.l, y: H / 2 }, 'no points yet'));
      return root;
    }
    if (x1 === x0) { x1 = x0 + 1; }
    if (y1 === y0) { y0 -= 1; y1 += 1; }
    const pad = (y1 - y0) * 0.05; y0 -= pad; y1 += pad;
    const X = (x) => m.l + (x - x0) / (x1 - x0) * (W - m.l - m.r);
    const Y = (y) => H - m.b - (y - y0) / (y1 - y0) * (H - m.t - m.b);
    for (let i = 0; i <= 4; i++) {
      const y = y0 + (y1 - y0) * i / 4;
      root.appendChild(svg('line', { class: 'grid', x1: m.l, x2: W - m.r, y1: Y(y), y2: Y(y) }));
      root.appendChild(svg('text', { x: 4, y: Y(y) + 4 }, Math.abs(y) >= 1000 ? y.toExponential(1) : y.toFixed(Math.abs(y) < 10 ? 2 : 0)));
    }
    root.appendChild(svg('line', { class: 'axis', x1: m.l, x2: W - m.r, y1: H - m.b, y2: H - m.b }));
    root.appendChild(svg('line', { class: 'axis', x1: m.l, x2: m.l, y1: m.t, y2: H - m.b }));
    root.appendChild(svg('text', { x: m.l, y: H - 8 }, String(x0)));
    root.appendChild(svg('text', { x: W - m.r - 60, y: H - 8 }, String(x1)));
    root.appendChild(svg('text', { x: W / 2 - 40, y: H - 8 }, xLabel));
    series.forEach((s) => {
      if (s.points.length === 0) return;
      const color = PALETTE[s.color % PALETTE.length];
      const points = s.points.map((p) => X(p[0]).toFixed(1) + ',' + Y(p[1]).toFixed(1)).join(' ');
      root.appendChild(svg('polyline', { class: 'curve', points, fill: 'none', stroke: color, 'stroke-width': 2 }));
      s.points.forEach((p) => root.appendChild(svg('circle', { cx: X(p[0]).toFixed(1), cy: Y(p[1]).toFixed(1), r: 2.5, fill: color })));
    });
    return root;
  }
  function legend(series) {
    return el('div', { class: 'legend' }, series.map((s) => el('span', {}, el('i', { class: 'c' + (s.color % 8) }), s.name)));
  }

  // Minimal highlighting: comments, strings, numbers, keywords, calls; each token a text span.
  const TOKENS = /(\/\/.*$)|("(?:[^"\\]|\\.)*")|(\b\d+(?:\.\d+)?(?:[eE][+-]?\d+)?(?:_?f32|_?f64)?\b)|(\b(?:fn|let|mut|if|else|return|const|function|for|while|match|as|pub|use|struct|impl|true|false|loop|break|continue|in|f32|f64|i32|u32|bool)\b)|(\b[A-Za-z_][A-Za-z0-9_]*(?=\s*\())/g;
  const KINDS = ['tok-com', 'tok-str', 'tok-num', 'tok-kw', 'tok-fn'];
  function codeView(source, diagLines) {
    const box = el('pre', { class: 'code' });
    str(source).split('\n').forEach((line, i) => {
      const ln = el('span', { class: 'ln' + (diagLines.has(i + 1) ? ' diag' : '') });
      let last = 0;
      line.replace(TOKENS, (m, ...groups) => {
        const at = groups[groups.length - 2];
        if (at > last) ln.appendChild(document.createTextNode(line.slice(last, at)));
        const g = groups.slice(0, 5).findIndex((x) => x !== undefined);
        ln.appendChild(el('span', { class: KINDS[g], text: m }));
        last = at + m.length;
        return m;
      });
      if (last < line.length) ln.appendChild(document.createTextNode(line.slice(last)));
      ln.appendChild(document.createTextNode('\n'));
      box.appendChild(ln);
    });
    return box;
  }
  function diagnosticLines(text) {
    const lines = new Set();
    for (const m of str(text).matchAll(/\bline (\d+)\b/g)) lines.add(Number(m[1]));
    return lines;
  }

  // ---- one run's panel ----
  function panel(r) {
    const R = run(r);
    if (R.dom) return R.dom;
    const root = el('section', { class: 'run', id: 'run-' + r, 'data-run': r });
    const dom = {
      root,
      title: el('span'),
      status: el('span', { class: 'badge' }),
      meta: el('div', { class: 'kv muted' }),
      feedback: el('div', { class: 'feedback', hidden: true }),
      best: el('div', { class: 'best' }),
      trace: el('div'),
      config: el('pre'),
      iterations: el('div'),
      more: el('div', { class: 'muted' }),
      its: new Map(),
    };
    root.appendChild(el('h2', {}, dom.title, dom.status));
    root.appendChild(dom.meta);
    root.appendChild(dom.feedback);
    root.appendChild(el('h3', { text: 'Best candidate so far' }));
    root.appendChild(dom.best);
    root.appendChild(dom.trace);
    root.appendChild(el('details', {}, el('summary', { text: 'Run config (config.toml)' }), dom.config));
    root.appendChild(el('h3', { text: 'Iterations' }));
    root.appendChild(dom.iterations);
    root.appendChild(dom.more);
    buildFeedback(r, dom);
    document.getElementById('runs').appendChild(root);
    R.dom = dom;
    return dom;
  }

  function buildFeedback(r, dom) {
    const text = el('textarea', { id: 'note-' + r, maxlength: 2000, placeholder: 'What do you see? (e.g. "the cart drifts to the right edge")' });
    const count = el('span', { class: 'muted' });
    const message = el('span', { class: 'muted', id: 'note-status-' + r });
    const send = el('button', { class: 'primary', id: 'send-' + r, type: 'button', text: 'Send note to the Analysis' });
    const skip = el('button', { id: 'skip-' + r, type: 'button', text: 'Go on without a note' });
    const ask = el('input', { type: 'checkbox', id: 'ask-' + r });
    const question = el('div');
    const form = el('div', { class: 'waiting' }, question, text, el('div', { class: 'row' }, send, skip, count, message));
    const toggle = el('label', {}, ask, ' ask me for a note after each iteration\'s trainings');
    dom.feedback.appendChild(form);
    dom.feedback.appendChild(toggle);
    dom.fb = { text, count, message, send, skip, ask, question, form, toggle };
    const max = () => (summary && summary.max_note_chars) || 2000;
    text.addEventListener('input', () => { count.textContent = text.value.length + ' / ' + max(); });
    async function post(note) {
      const R = run(r);
      if (R.waiting === null) return;
      message.textContent = 'sending…';
      try {
        const resp = await fetch('/api/runs/' + r + '/feedback', {
          method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ k: R.waiting, note }),
        });
        const body = await resp.json().catch(() => ({}));
        if (resp.ok) { message.textContent = note === null ? 'going on without a note' : 'sent'; text.value = ''; }
        else message.textContent = 'refused: ' + str(body.error);
      } catch (err) { message.textContent = 'not sent: ' + str(err); }
    }
    send.addEventListener('click', () => post(text.value));
    skip.addEventListener('click', () => post(null));
    ask.addEventListener('change', async () => {
      try {
        await fetch('/api/runs/' + r + '/feedback/wanted', {
          method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify({ on: ask.checked }),
        });
      } catch (_) { /* shown by the next state */ }
      refreshState();
    });
  }

  function renderRun(r) {
    const R = run(r);
    const dom = panel(r);
    const s = summary && summary.runs[r];
    dom.root.dataset.events = String(R.events);
    dom.title.textContent = s ? s.name : 'run ' + r;
    const waitingText = R.waiting !== null ? 'waiting for a note on iteration ' + R.waiting : null;
    const last = [...R.its.keys()].sort((a, b) => a - b).pop();
    dom.status.textContent = R.finished ? 'finished' : waitingText || (R.started ? 'running' + (last !== undefined ? ': iteration ' + last : '') : 'not started');
    dom.status.className = 'badge' + (R.finished ? '' : ' live');
    if (s) {
      replace(dom.meta,
        el('span', {}, el('b', { text: 'dir ' }), s.dir),
        el('span', {}, el('b', { text: 'env ' }), str(s.env || R.env)),
        el('span', {}, el('b', { text: 'method ' }), str(s.method || R.method)),
        el('span', {}, el('b', { text: 'random play ' }), fmt(s.random_fitness !== null ? s.random_fitness : R.random, 1)),
        el('span', {}, el('b', { text: 'events ' }), String(R.events)),
        s.log && s.log.error ? el('span', { class: 'error', text: s.log.error }) : null,
        s.log && s.log.skipped ? el('span', { class: 'error', text: s.log.skipped + ' unreadable event lines skipped' }) : null,
        s.state_error ? el('span', { class: 'error', text: s.state_error }) : null);
      dom.config.textContent = s.config && s.config.toml ? s.config.toml : str(s.config && s.config.error);
    }
    renderFeedback(r, R, dom, s);
    renderBest(r, R, dom, s);
    renderTrace(R, dom);
    const ks = [...R.its.keys()].sort((a, b) => b - a);
    for (const k of ks.slice(0, MAX_ITERATIONS_SHOWN)) renderIteration(r, R, k, dom);
    dom.more.textContent = ks.length > MAX_ITERATIONS_SHOWN
      ? (ks.length - MAX_ITERATIONS_SHOWN) + ' older iteration(s) not shown (the last ' + MAX_ITERATIONS_SHOWN + ' are); /state and /api/runs/' + r + '/iterations/K have them all' : '';
  }

  function renderFeedback(r, R, dom, s) {
    const fb = dom.fb;
    const channel = s && s.feedback;
    const accepts = !!(channel && channel.accepts);
    const waiting = R.waiting !== null;
    dom.feedback.hidden = !(waiting || accepts);
    fb.form.hidden = !waiting;
    fb.toggle.hidden = !accepts;
    if (channel) fb.ask.checked = !!channel.wanted;
    fb.send.disabled = !accepts;
    fb.skip.disabled = !accepts;
    fb.text.disabled = !accepts;
    const timeout = channel && channel.timeout_s ? ' (the run goes on by itself after ' + fmt(channel.timeout_s, 0) + ' s)' : '';
    fb.question.textContent = waiting
      ? (accepts
        ? 'Iteration ' + R.waiting + ' has trained. Your note goes into its Analysis prompt' + timeout + ':'
        : 'The run waits for a note on iteration ' + R.waiting + '; give it on the dashboard of the `dycot run` that runs it.')
      : '';
  }

  // The best trained candidate the events tell of, before state.json has it.
  function liveBest(R) {
    let best = null;
    for (const it of R.its.values()) {
      for (const c of it.cands.values()) {
        if (c.state === 'trained' && c.fitness !== null && (!best || c.fitness > best.fitness)) best = { k: it.k, j: c.j, fitness: c.fitness };
      }
    }
    return best;
  }

  function renderBest(r, R, dom, s) {
    const b = s && s.best;
    const lb = liveBest(R);
    const key = b ? [b.iteration, b.candidate, b.fitness, s.has_episode].join(':') : lb ? 'live:' + [lb.k, lb.j, lb.fitness].join(':') : 'none';
    if (dom.bestKey === key) return;
    dom.bestKey = key;
    if (!b && lb) {
      replace(dom.best, el('span', {}, 'iteration ' + lb.k + ', candidate ' + lb.j + ': fitness ' + fmt(lb.fitness, 1),
        el('span', { class: 'muted', text: ' (its iteration is not finished yet; the episode and code follow when it is)' })));
      return;
    }
    if (!b) { replace(dom.best, el('span', { class: 'muted', text: 'none trained yet' })); return; }
    const facts = el('div', {},
      el('div', {}, 'iteration ' + b.iteration + ', candidate ' + b.candidate + ': fitness ' + fmt(b.fitness, 1)),
      el('div', { class: 'muted' }, 'model ' + str(b.model) + ', ' + str(b.lang)),
      b.snippet ? codeView(b.snippet, new Set()) : null);
    const gif = s.has_episode ? el('img', { src: '/api/runs/' + r + '/best.gif?v=' + encodeURIComponent(key), alt: 'an episode of the best policy' }) : null;
    replace(dom.best, gif, facts);
  }

  function renderTrace(R, dom) {
    const its = [...R.its.values()].sort((a, b) => a.k - b.k);
    const key = its.map((i) => [i.k, i.temperature, i.entropy, i.confidence].join(',')).join(';');
    if (dom.traceKey === key) return;
    dom.traceKey = key;
    const series = [
      { name: 'T_k (temperature)', color: 0, points: its.filter((i) => i.temperature !== null).map((i) => [i.k, i.temperature]) },
      { name: 'H_k (entropy)', color: 1, points: its.filter((i) => i.entropy !== null).map((i) => [i.k, i.entropy]) },
      { name: 'C_k (confidence)', color: 2, points: its.filter((i) => i.confidence !== null).map((i) => [i.k, i.confidence]) },
    ];
    replace(dom.trace, lineChart('Controllers per iteration', 'iteration k', series, { height: 170 }), legend(series));
  }

  function renderIteration(r, R, k, dom) {
    const it = R.its.get(k);
    const d = R.details.get(k);
    let v = dom.its.get(k);
    if (!v) {
      v = {
        root: el('details', { class: 'iteration', id: 'iter-' + r + '-' + k, open: true }),
        head: el('summary'), kv: el('div', { class: 'kv' }), models: el('div', { class: 'kv muted' }),
        plan: el('div'), table: el('table', { class: 'cands' }), curves: el('div'), detail: el('div'),
        analysis: el('div'), note: el('div'), rows: new Map(),
      };
      append(v.root, [v.head, v.kv, v.models, v.plan, v.curves, v.table, v.detail, v.note, v.analysis]);
      v.table.appendChild(el('tr', {}, ['#', 'origin', 'model', 'state', 'training', 'fitness', 'why'].map((h) => el('th', { text: h }))));
      // Newest first: insert before the previous newest.
      let after;
      for (const x of dom.its.keys()) if (x > k && (after === undefined || x < after)) after = x;
      dom.iterations.insertBefore(v.root, after === undefined ? dom.iterations.firstChild : dom.its.get(after).root.nextSibling);
      dom.its.set(k, v);
    }
    v.head.textContent = 'Iteration ' + k + (it.ended ? '' : ' (running)') + (it.waiting ? ' — waiting for a note' : '');
    replace(v.kv,
      el('span', {}, el('b', { text: 'T_k ' }), fmt(it.temperature, 3)),
      el('span', {}, el('b', { text: 'H_k ' }), fmt(it.entropy, 3)),
      el('span', {}, el('b', { text: 'C_k ' }), it.ended && it.confidence === null ? '∞' : fmt(it.confidence, 3)),
      el('span', {}, el('b', { text: 'mode ' }), str(it.mode)),
      it.best !== null ? el('span', {}, el('b', { text: 'best ' }), 'candidate ' + it.best + ' (fitness ' + fmt(it.bestFitness, 1) + ')') : null,
      it.seconds !== null ? el('span', {}, el('b', { text: 'took ' }), fmt(it.seconds, 0) + ' s') : null);
    const models = Object.assign({}, (d && d.models) || {}, it.models);
    replace(v.models, Object.entries(models).map(([stage, m]) => el('span', {}, el('b', { text: stage + ': ' }), str(m))));
    const planKey = d ? d.analysis_content || (d.plan && d.plan.objective) || '' : '';
    if (v.planKey !== planKey) {
      v.planKey = planKey;
      replace(v.plan, planKey ? el('details', {}, el('summary', { text: 'What the Code stage worked from (plan / previous Analysis)' }), el('pre', { text: planKey })) : null);
    }
    // Candidates: rows from the events, details from the files.
    const cands = new Map(it.cands);
    ((d && d.candidates) || []).forEach((c) => { if (!cands.has(c.index)) cands.set(c.index, candidate(it, c.index)); });
    for (const j of [...cands.keys()].sort((a, b) => a - b)) {
      const c = cands.get(j);
      const dc = d && d.candidates ? d.candidates.find((x) => x.index === j) : null;
      let row = v.rows.get(j);
      if (!row) {
        row = el('tr', { class: 'cand', id: 'cand-' + r + '-' + k + '-' + j, 'data-candidate': j });
        row.addEventListener('click', () => { R.selected = R.selected && R.selected.k === k && R.selected.j === j ? null : { k, j }; v.detailKey = null; dirty(r); });
        v.table.appendChild(row);
        v.rows.set(j, row);
      }
      row.classList.toggle('selected', !!(R.selected && R.selected.k === k && R.selected.j === j));
      const progress = c.total ? el('progress', { max: c.total, value: Math.min(c.steps, c.total) }) : null;
      const good = ['usable', 'training', 'trained'].includes(c.state);
      const repairs = c.repairs || (dc ? (dc.attempts || []).filter((a) => str(a.by).startsWith('repair:')).length : 0);
      const why = good
        ? (repairs ? 'usable after ' + repairs + ' repair(s)' : '')
        : c.error || (dc && dc.train && dc.train.error && dc.train.error.message) || '';
      row.dataset.state = c.state;
      replace(row,
        el('td', { class: 'num', text: j }),
        el('td', { text: dc ? dc.origin : '' }),
        el('td', { text: dc ? dc.model : '' }),
        el('td', {}, stateBadge(c.state), c.findings.length ? el('span', { class: 'muted', text: ' ' + c.findings.length + ' fuzz finding(s)' }) : null),
        el('td', {}, progress, c.total ? ' ' + c.steps + ' / ' + c.total : ''),
        el('td', { class: 'num', text: fmt(c.fitness !== null ? c.fitness : dc && dc.train ? dc.train.fitness : null, 1) }),
        el('td', { class: 'muted', text: str(why).split('\n')[0].slice(0, 160) }));
    }
    // Curves: live points, or the trained curve from the files.
    const curveKey = it.curveVersion + ':' + (R.detailVersion.get(k) || 0);
    if (v.curveKey !== curveKey) {
      v.curveKey = curveKey;
      const series = [...cands.keys()].sort((a, b) => a - b).map((j) => {
        const dc = d && d.candidates ? d.candidates.find((x) => x.index === j) : null;
        const trained = dc && dc.train && dc.train.curve ? dc.train.curve.map((p) => [p.steps, p.fitness_mean]) : [];
        const live = cands.get(j).points;
        return { name: 'candidate ' + j, color: j, points: trained.length >= live.length ? trained : live };
      });
      replace(v.curves, lineChart('Iteration ' + k + ': fitness while training', 'environment steps', series), legend(series));
    }
    // The selected candidate.
    const sel = R.selected && R.selected.k === k ? R.selected.j : null;
    const detailKey = sel === null ? 'none' : sel + ':' + (R.detailVersion.get(k) || 0);
    if (v.detailKey !== detailKey) {
      v.detailKey = detailKey;
      replace(v.detail, sel === null ? null : candidateDetail(cands.get(sel), d && d.candidates ? d.candidates.find((x) => x.index === sel) : null));
    }
    const note = it.feedback || (d && d.feedback ? { note: d.feedback, from: '' } : null);
    replace(v.note, note && note.note !== null ? el('div', { class: 'feedback' }, el('b', { text: 'Your note for the Analysis: ' }), el('pre', { text: note.note })) : null);
    const a = d && d.analysis;
    const analysisKey = a ? str(a.model) + str(a.text) + str(a.error) : it.analysis ? 'pending' + str(it.analysis.error) : '';
    if (v.analysisKey !== analysisKey) {
      v.analysisKey = analysisKey;
      replace(v.analysis, a
        ? el('div', { class: 'analysis' }, el('h3', { text: 'Analysis (' + str(a.model) + ')' }), a.error ? el('div', { class: 'error', text: a.error }) : null, el('pre', { class: 'analysis-text', text: str(a.text) }))
        : it.analysis ? el('div', { class: 'muted', text: 'Analysis by ' + it.analysis.model + (it.analysis.error ? ' failed: ' + it.analysis.error : ' done') }) : null);
    }
  }

  function candidateDetail(c, dc) {
    const box = el('div', { class: 'detail' });
    if (!dc) { box.appendChild(el('div', { class: 'muted', text: 'candidate ' + c.j + ': ' + c.state + ' (its record is written when its checks finish)' })); return box; }
    const attempts = dc.attempts || [];
    const lastAttempt = attempts[attempts.length - 1];
    const source = dc.snippet || (lastAttempt && lastAttempt.source) || '';
    box.appendChild(el('h3', { text: 'Candidate ' + dc.index + ' (' + str(dc.origin) + ', ' + str(dc.lang) + ', ' + str(dc.model) + '): ' + str(dc.status) }));
    if (dc.contributions && dc.contributions.length) {
      const t = el('table', {}, el('tr', {}, el('th', { text: 'component' }), el('th', { class: 'num', text: 'weight' }), el('th', { class: 'num', text: 'contribution (last checkpoint)' })));
      dc.contributions.forEach((x) => t.appendChild(el('tr', {}, el('td', { text: x.name }), el('td', { class: 'num', text: fmt(x.weight) }), el('td', { class: 'num', text: fmt(x.contribution, 3) }))));
      box.appendChild(t);
    }
    if (dc.train && dc.train.curve && dc.train.curve.length) {
      box.appendChild(lineChart('Candidate ' + dc.index + ': fitness', 'environment steps', [{ name: 'fitness', color: dc.index, points: dc.train.curve.map((p) => [p.steps, p.fitness_mean]) }], { height: 160 }));
    }
    if (dc.train && dc.train.error) box.appendChild(el('div', { class: 'error', text: 'training stopped at step ' + dc.train.error.step + ' (' + str(dc.train.error.kind) + '): ' + str(dc.train.error.message) }));
    box.appendChild(el('h3', { text: dc.snippet ? 'Reward code' : 'Code of the last attempt' }));
    box.appendChild(codeView(source, dc.snippet ? new Set() : diagnosticLines(lastAttempt && lastAttempt.error)));
    (dc.fuzz || []).forEach((f) => box.appendChild(el('div', { class: 'finding' },
      el('b', { text: 'fuzzer: ' + str(f.kind) + ' [' + str(f.class) + ']' + (f.blocked ? ', sent to Repair' : ', trained anyway') + ' (attempt ' + f.attempt + ')' }),
      el('pre', { text: str(f.detail) }))));
    box.appendChild(el('h3', { text: 'Attempts' }));
    attempts.forEach((a, i) => {
      box.appendChild(el('details', { class: 'attempt' },
        el('summary', { text: (i + 1) + '. ' + str(a.by) + (a.error_kind ? ': ' + str(a.error_kind) : ': passed') }),
        a.error ? el('pre', { class: 'error', text: str(a.error) }) : null,
        a.source && a.source !== source ? codeView(a.source, diagnosticLines(a.error)) : null,
        el('div', { class: 'muted', text: 'the model\'s answer:' }),
        el('pre', { class: 'answer', text: str(a.answer) })));
    });
    return box;
  }

  function renderCompare() {
    const rows = ((summary && summary.runs) || []).map((s) => s.compare).filter((x) => x);
    const section = document.getElementById('compare');
    section.hidden = rows.length === 0;
    const table = document.getElementById('compare-table');
    const cols = [
      ['run', (x) => x.run], ['env', (x) => x.env], ['method', (x) => x.method], ['mode', (x) => x.mode],
      ['usable', (x) => x.outcomes.usable + '/' + x.outcomes.generated], ['trained', (x) => x.outcomes.trained],
      ['final', (x) => fmt(x.final_fitness)], ['steps≥th', (x) => x.steps_to_threshold === null ? '–' : x.steps_to_threshold],
      ['success', (x) => fmt(x.success_rate)], ['early', (x) => fmt(x.early_success_rate)], ['late gain', (x) => fmt(x.late_stage_gain)],
      ['avg', (x) => fmt(x.avg_fitness)], ['max', (x) => fmt(x.max_fitness)], ['min', (x) => fmt(x.min_fitness)],
      ['std', (x) => fmt(x.std_fitness)], ['eff', (x) => fmt(x.efficiency_ratio)], ['N', (x) => x.n],
    ];
    replace(table, el('tr', {}, cols.map(([h]) => el('th', { text: h }))),
      rows.map((x) => el('tr', {}, cols.map(([, f], i) => el('td', { class: i > 3 ? 'num' : '', text: str(f(x)) })))));
    let text = document.getElementById('compare-text');
    if (!text) {
      text = el('pre', { id: 'compare-text' });
      section.appendChild(el('details', {}, el('summary', { text: 'as `dycot compare` prints it' }), text));
    }
    text.textContent = str(summary && summary.compare_table);
  }

  // ---- start: the state, then the events (history first, then live) ----
  async function start() {
    const badge = document.getElementById('connection');
    try {
      const resp = await fetch('/state');
      if (resp.ok) summary = await resp.json();
      else refreshState();
    } catch (_) { refreshState(); /* the events still come meanwhile */ }
    ((summary && summary.runs) || []).forEach((_, r) => dirty(r));
    renderCompare();
    connect();
  }

  // The event stream; after an error (the server gone, a 503 when it has too many streams)
  // the page opens a new one itself, waiting longer each time, going on from the last event.
  let lastId = null;
  let backoff = 1000;
  function connect() {
    const badge = document.getElementById('connection');
    const source = new EventSource('/events' + (lastId ? '?last=' + encodeURIComponent(lastId) : ''));
    source.addEventListener('open', () => { badge.textContent = 'live'; badge.className = 'badge live'; backoff = 1000; });
    source.addEventListener('error', () => {
      badge.textContent = 'disconnected (retrying)'; badge.className = 'badge down';
      source.close();
      const wait = backoff;
      backoff = Math.min(backoff * 2, 30000);
      setTimeout(connect, wait + Math.floor(Math.random() * 500));
    });
    source.addEventListener('run', (m) => {
      if (m.lastEventId) lastId = m.lastEventId;
      let d;
      try { d = JSON.parse(m.data); } catch (_) { return; }
      if (d && index(d.run) !== null && d.e && typeof d.e === 'object' && !Array.isArray(d.e)) {
        try { apply(d.run, d.e); } catch (_) { /* a malformed event is ignored */ }
      }
    });
    source.addEventListener('reset', () => location.reload());
  }
  start();
})();
