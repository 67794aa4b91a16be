// The operator link (docs/operator_link.md, protocol v1) from the page: wss://
// on the page's own origin. Text JSON both ways, binary video frames in.

export const CLOSE_REPLACED = 4001;

export function realtimeNs() {
  // The realtime clock [ns since the epoch] as a Number (sub-microsecond digits are lost; fine for latency).
  return Math.round((performance.timeOrigin + performance.now()) * 1e6);
}

export class Link extends EventTarget {
  constructor(url, token, clientName) {
    super();
    this.url = url;
    this.token = token;
    this.clientName = clientName;
    this.ws = null;
    this.state = 'idle'; // idle | connecting | open | refused | replaced | closed
    this.welcome = null;
    this.lastError = null; // {reason, detail, at}
    this.errors = {}; // reason -> count
    this.rtts = []; // ms, newest last
    this.offsetNs = 0; // server realtime - client realtime, from ping / pong
    this.pingTimer = null;
    this.retryTimer = null;
    this.sent = 0;
  }

  connect() {
    clearTimeout(this.retryTimer);
    this.state = 'connecting';
    const ws = new WebSocket(this.url);
    ws.binaryType = 'arraybuffer';
    this.ws = ws;
    ws.onopen = () => {
      ws.send(JSON.stringify({ type: 'hello', version: 1, token: this.token, client: this.clientName }));
    };
    ws.onmessage = (event) => this._onMessage(event);
    ws.onclose = (event) => {
      if (this.ws !== ws) return;
      clearInterval(this.pingTimer);
      this.ws = null;
      if (event.code === 1008) {
        this.state = 'refused';
        this.lastError = { reason: event.reason || (this.lastError && this.lastError.reason) || 'refused', detail: 'the server refused the connection', at: performance.now() };
      } else if (event.code === CLOSE_REPLACED) {
        this.state = 'replaced';
      } else {
        this.state = 'closed';
        this.retryTimer = setTimeout(() => this.connect(), 1000); // Wi-Fi drop, server restart
      }
      this.dispatchEvent(new CustomEvent('state', { detail: { code: event.code, reason: event.reason } }));
    };
    this.dispatchEvent(new CustomEvent('state', { detail: {} }));
  }

  close() {
    clearTimeout(this.retryTimer);
    clearInterval(this.pingTimer);
    const ws = this.ws;
    this.ws = null;
    this.state = 'closed';
    if (ws) ws.close(1000, 'page closed');
  }

  get open() {
    return this.state === 'open' && this.ws !== null && this.ws.readyState === WebSocket.OPEN;
  }

  send(message) {
    if (!this.open) return false;
    this.ws.send(JSON.stringify(message));
    this.sent += 1;
    return true;
  }

  // Bytes waiting in the socket: the page skips a sample rather than queue them.
  get buffered() {
    return this.ws ? this.ws.bufferedAmount : 0;
  }

  latencyMs() {
    if (this.rtts.length === 0) return null;
    const sorted = [...this.rtts].sort((a, b) => a - b);
    return sorted[Math.floor(sorted.length / 2)] / 2;
  }

  _ping() {
    this.send({ type: 'ping', t: realtimeNs() });
  }

  _onMessage(event) {
    if (event.data instanceof ArrayBuffer) {
      this.dispatchEvent(new CustomEvent('frame', { detail: { buffer: event.data, receivedAt: performance.now(), receivedNs: realtimeNs() } }));
      return;
    }
    let msg;
    try {
      msg = JSON.parse(event.data);
    } catch {
      return;
    }
    switch (msg.type) {
      case 'welcome':
        this.state = 'open';
        this.welcome = msg;
        this.lastError = null;
        this._ping();
        this.pingTimer = setInterval(() => this._ping(), 500);
        this.dispatchEvent(new CustomEvent('state', { detail: {} }));
        break;
      case 'pong': {
        const t4 = realtimeNs();
        const rtt = (t4 - msg.t - (msg.server_send_ns - msg.server_receive_ns)) / 1e6;
        if (Number.isFinite(rtt) && rtt >= 0) {
          this.rtts.push(rtt);
          if (this.rtts.length > 20) this.rtts.shift();
          this.offsetNs = (msg.server_receive_ns - msg.t + (msg.server_send_ns - t4)) / 2;
        }
        break;
      }
      case 'error':
        this.lastError = { reason: String(msg.reason), detail: String(msg.detail ?? ''), at: performance.now() };
        this.errors[msg.reason] = (this.errors[msg.reason] || 0) + 1;
        this.dispatchEvent(new CustomEvent('rejected', { detail: this.lastError }));
        break;
      case 'status':
      case 'robot_head':
        this.dispatchEvent(new CustomEvent(msg.type, { detail: msg }));
        break;
      default:
        break;
    }
  }
}
