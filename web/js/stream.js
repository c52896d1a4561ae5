// Ingest: the WebSocket /ws (docs/design.md section 5). It only parses and hands messages on; it
// never touches a chart (drawing happens on requestAnimationFrame, in charts.js). When the
// socket closes it reconnects by itself with a capped back-off, so a server restart is ridden
// out without a page reload.

const BACKOFF_MS = [250, 500, 1000, 2000];

export class Stream {
  /**
   * @param {() => string} url builds the URL at each (re)connect (the token may change)
   * @param {{
   *   hello?: (status: object, columns?: string[]) => void,
   *   samples?: (frame: object, recvMs: number) => void,
   *   event?: (ev: object) => void,
   *   gap?: (msg: object) => void,
   *   state?: (state: "connecting"|"connected"|"reconnecting"|"closed", attempt: number) => void,
   * }} on
   */
  constructor(url, on) {
    this.url = url;
    this.on = on;
    this.ws = null;
    this.attempt = 0;
    this.timer = null;
    this.stopped = false;
    this.messages = 0;
  }

  start() {
    this.stopped = false;
    this._open();
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.ws) this.ws.close();
  }

  _state(s) {
    if (this.on.state) this.on.state(s, this.attempt);
  }

  _open() {
    this._state(this.attempt === 0 ? "connecting" : "reconnecting");
    let ws;
    try {
      ws = new WebSocket(this.url());
    } catch (err) {
      this._retry();
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.attempt = 0;
      this._state("connected");
    };
    ws.onmessage = (ev) => this._message(ev.data);
    ws.onclose = () => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (this.stopped) this._state("closed");
      else this._retry();
    };
    // onerror is always followed by onclose; nothing to do here, and no console noise.
    ws.onerror = () => {};
  }

  _retry() {
    const delay = BACKOFF_MS[Math.min(this.attempt, BACKOFF_MS.length - 1)];
    this.attempt += 1;
    this._state("reconnecting");
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this._open(), delay);
  }

  _message(text) {
    const recvMs = Date.now();
    let m;
    try {
      m = JSON.parse(text);
    } catch {
      return; // not ours
    }
    this.messages += 1;
    switch (m && m.type) {
      case "hello":
        if (this.on.hello) this.on.hello(m.status || {}, m.columns);
        break;
      case "samples":
        if (this.on.samples) this.on.samples(m, recvMs);
        break;
      case "event":
        if (this.on.event) this.on.event(m);
        break;
      case "gap":
        if (this.on.gap) this.on.gap(m);
        break;
      default:
        break; // unknown types are ignored, as the contract allows the server to add some
    }
  }
}
