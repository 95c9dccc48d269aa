--[[
  birotor_failsafe.lua: ArduCopter output path of the birotor failsafe (companion computer).

  The companion streams SET_ACTUATOR_CONTROL_TARGET (#139, common.xml) at its control rate:
    controls[1..4]  command of ArduPilot motor 1..4 (SERVOn_FUNCTION 33..36) as a fraction 0..1 of
                    the rotor-speed range; applied as MOT_PWM_MIN + f (MOT_PWM_MAX - MOT_PWM_MIN) us
    group_mlx       0;  target_system / target_component: this autopilot
  Why #139: it exists in common.xml, ArduPilot has no handler of its own for it (so nothing else acts
  on it), scripting receives it (mavlink:register_rx_msgid), and one 43-byte message carries all four
  motors with a timestamp; it is also what PX4 <= 1.13 takes, so the daemon encodes it one way.

  Rules:
    * only from the companion BRF_SYSID / BRF_COMPID and addressed to this vehicle; anything else is
      counted and ignored (reported in STATUSTEXT at most every 5 s);
    * NaN, infinite or out-of-range controls reject the whole message (never applied);
    * a stamped command (time_usec > 0: the vehicle sample it answers, on this autopilot's boot clock) more
      than BRF_MAX_AGE_MS from the autopilot's clock is refused (a replay from earlier in the flight or from
      another boot), and so is one older than the newest applied in this engagement (an old command replayed
      into the live stream); an unstamped one (0: the daemon's first, before it has a sample) is taken only
      until the first stamped command of an engagement.  MAVLink 2 signing on the companion's port is what
      authenticates the sender; these rules bound what a replay can do without it;
    * the first valid command while armed engages (STATUSTEXT); commands are applied only while armed
      and not in emergency stop: a disarm (the pilot's, or ArduPilot's at touchdown) or an E-stop
      while engaged sets the outputs to MOT_PWM_MIN at once and releases; each command is applied with
      SRV_Channels:set_output_pwm_chan_timeout(chan, pwm, BRF_TIMEOUT_MS), so a silent companion
      releases the motors by itself within BRF_TIMEOUT_MS;
    * while engaged ArduPilot's crash check (FS_CRASH_CHECK) is off and FLIGHT_OPTIONS bits 0 and 1
      (thrust-loss check, yaw-imbalance warning) are set, so that neither disarms nor fights the
      landing; both are restored at release (STATUSTEXT);
    * the reflex (BRF_RFX_EN 1, set by the companion with its airframe's BRF_RFX_ACC, _TUP, _TDN): while the
      companion's HEARTBEAT is fresh and the vehicle flies on ArduPilot's own outputs more than BRF_RFX_MINH
      above home (the gear's ground reaction at a touchdown reads as a lost motor), the script judges every
      new gyro sample of ins:get_gyro(0) against ArduPilot's motor outputs, as the companion's model detector
      does (failsafe/core/model_detector.py, roll and pitch): each output through the motor lag to a rotor
      speed, the roll and pitch accelerations they give (through the same 2-pole low-pass, INS_GYRO_FILTER at
      SCHED_LOOP_RATE, that filtered the gyro), the residual against the differenced gyro, less a slow
      baseline, projected on each motor's signature as a lost fraction of its thrust, into a one-sided CUSUM
      of (fraction - BRF_RFX_DRIFT) x dt.  A CUSUM over BRF_RFX_THR ms names the motor: the script stops it
      and its opposite at once, holds the other two at the birotor's hover (sqrt 2 x the quad's hover
      output), says "BRF: reflex: motor N lost" (which the companion acts on) and turns the checks off.  The
      companion's first command takes over from the hold ("BRF: engaged"); without one within BRF_RFX_HOLD
      ms the outputs are released to ArduPilot.  The CUSUM's peak each second, as a fraction of the
      threshold, is NAMED_VALUE_FLOAT "BRF_RPK" (the margin of a healthy flight).  The link is not in this path;
    * it asks to run every BRF_PERIOD_MS = 1 ms, the shortest period that still yields the scripting
      thread (0 busy-spins it: tens of kHz in SITL, a whole core), drains every queued message per loop,
      and reports its loop rate once a second as NAMED_VALUE_FLOAT "BRF_HZ" and the commands applied
      per second as "BRF_CMD".
--]]

local PARAM_KEY = 87 -- unique scripting parameter-table key
local PREFIX = "BRF_"
local MSGID = 139 -- SET_ACTUATOR_CONTROL_TARGET

assert(param:add_table(PARAM_KEY, PREFIX, 14), "BRF: could not add the parameter table")
local function add(idx, name, default)
  assert(param:add_param(PARAM_KEY, idx, name, default), "BRF: could not add " .. PREFIX .. name)
  local p = Parameter()
  assert(p:init(PREFIX .. name), "BRF: no parameter " .. PREFIX .. name)
  return p
end
--[[
  // @Param: BRF_ENABLE
  // @DisplayName: Birotor failsafe enable
  // @Description: Apply the companion computer's motor commands (SET_ACTUATOR_CONTROL_TARGET); 0 ignores every command
  // @Values: 0:Disabled,1:Enabled
  // @User: Standard
--]]
local BRF_ENABLE = add(1, "ENABLE", 1)
--[[
  // @Param: BRF_SYSID
  // @DisplayName: Birotor failsafe companion system id
  // @Description: MAVLink system id of the companion whose commands are applied (it shares the vehicle's, MAVLink convention)
  // @Range: 1 255
  // @User: Standard
--]]
local BRF_SYSID = add(2, "SYSID", 1)
--[[
  // @Param: BRF_COMPID
  // @DisplayName: Birotor failsafe companion component id
  // @Description: MAVLink component id of the companion whose commands are applied (191 is MAV_COMP_ID_ONBOARD_COMPUTER)
  // @Range: 1 255
  // @User: Standard
--]]
local BRF_COMPID = add(3, "COMPID", 191)
--[[
  // @Param: BRF_TIMEOUT_MS
  // @DisplayName: Birotor failsafe command timeout
  // @Description: The motor outputs revert to ArduPilot's this long after the companion's last command
  // @Units: ms
  // @Range: 20 1000
  // @User: Advanced
--]]
local BRF_TIMEOUT_MS = add(4, "TIMEOUT_MS", 100)
--[[
  // @Param: BRF_PERIOD_MS
  // @DisplayName: Birotor failsafe loop period
  // @Description: Time between the script's loops; 1 runs as often as the scheduler yields (0 would busy-spin the scripting thread)
  // @Units: ms
  // @Range: 1 20
  // @User: Advanced
--]]
local BRF_PERIOD_MS = add(5, "PERIOD_MS", 1)
--[[
  // @Param: BRF_MAX_AGE_MS
  // @DisplayName: Birotor failsafe command age limit
  // @Description: A stamped command (time_usec, the vehicle sample it answers) further than this from the autopilot's clock is refused as a replay
  // @Units: ms
  // @Range: 50 5000
  // @User: Advanced
--]]
local BRF_MAX_AGE_MS = add(6, "MAX_AGE_MS", 500)
--[[
  // @Param: BRF_RFX_EN
  // @DisplayName: Birotor failsafe reflex enable
  // @Description: Detect a lost motor in the script from the IMU and ArduPilot's outputs and stop it and its opposite at once, before the companion's stream (the companion sets it with the values below)
  // @Values: 0:Disabled,1:Enabled
  // @User: Standard
--]]
local BRF_RFX_EN = add(7, "RFX_EN", 0)
--[[
  // @Param: BRF_RFX_ACC
  // @DisplayName: Birotor failsafe reflex motor authority
  // @Description: Roll or pitch acceleration of one motor at full speed about the axis across its arm, kT w_max^2 l / I; 0 keeps the reflex off (the companion sets it from its airframe)
  // @Units: rad/s/s
  // @Range: 0 5000
  // @User: Advanced
--]]
local BRF_RFX_ACC = add(8, "RFX_ACC", 0)
--[[
  // @Param: BRF_RFX_TUP
  // @DisplayName: Birotor failsafe reflex motor spin-up time constant
  // @Description: First-order lag of the rotor speed to a higher output (the companion sets it from its airframe)
  // @Units: ms
  // @Range: 0 500
  // @User: Advanced
--]]
local BRF_RFX_TUP = add(9, "RFX_TUP", 30)
--[[
  // @Param: BRF_RFX_TDN
  // @DisplayName: Birotor failsafe reflex motor spin-down time constant
  // @Description: First-order lag of the rotor speed to a lower output (the companion sets it from its airframe)
  // @Units: ms
  // @Range: 0 500
  // @User: Advanced
--]]
local BRF_RFX_TDN = add(10, "RFX_TDN", 50)
--[[
  // @Param: BRF_RFX_THR
  // @DisplayName: Birotor failsafe reflex threshold
  // @Description: CUSUM of (lost thrust fraction - BRF_RFX_DRIFT) x dt that names a lost motor
  // @Units: ms
  // @Range: 0.1 100
  // @User: Advanced
--]]
local BRF_RFX_THR = add(11, "RFX_THR", 0.5)
--[[
  // @Param: BRF_RFX_DRIFT
  // @DisplayName: Birotor failsafe reflex drift
  // @Description: Lost fraction of a motor's own thrust tolerated without accumulating (a weak motor, a chipped propeller)
  // @Range: 0.05 1
  // @User: Advanced
--]]
local BRF_RFX_DRIFT = add(12, "RFX_DRIFT", 0.3)
--[[
  // @Param: BRF_RFX_HOLD
  // @DisplayName: Birotor failsafe reflex hold
  // @Description: How long the reflex holds its outputs for the companion's first command before releasing them to ArduPilot
  // @Units: ms
  // @Range: 20 2000
  // @User: Advanced
--]]
local BRF_RFX_HOLD = add(13, "RFX_HOLD", 200)
--[[
  // @Param: BRF_RFX_MINH
  // @DisplayName: Birotor failsafe reflex minimum height
  // @Description: Below this height above home nothing is judged: the ground's reaction on the gear at touchdown and lift-off is not in the model and reads as a lost motor (the companion sets it from its detection.model.min_height_m)
  // @Units: m
  // @Range: 0 100
  // @User: Advanced
--]]
local BRF_RFX_MINH = add(14, "RFX_MINH", 0.5)

local MSGID_HEARTBEAT = 0
local HEARTBEAT_FRESH_MS = 2500 -- the reflex acts only while the companion is heard (it sends 1 Hz HEARTBEATs)

mavlink:init(16, 2)
assert(mavlink:register_rx_msgid(MSGID), "BRF: could not register message 139")
assert(mavlink:register_rx_msgid(MSGID_HEARTBEAT), "BRF: could not register HEARTBEAT")

local function pget(...)
  for _, name in ipairs({ ... }) do
    local v = param:get(name)
    if v ~= nil then
      return v
    end
  end
  return nil
end

local motor_chan = {}
for i = 1, 4 do
  motor_chan[i] = SRV_Channels:find_channel(32 + i) -- Motor1..4
end

local engaged = false
local saved = {}
local last_cmd_ms = 0
local newest_us = 0 -- the newest time_usec applied in this engagement (0: none stamped yet)
local loops, cmds, rejected, last_report_ms, last_reject_text_ms = 0, 0, 0, 0, 0
local last_reason = ""
local companion_heard_ms = nil -- millis() of the companion's last HEARTBEAT

local function text(sev, s)
  gcs:send_text(sev, "BRF: " .. s)
end

local function checks_off()
  if saved.taken then
    return
  end
  saved.taken = true
  saved.crash = param:get("FS_CRASH_CHECK")
  saved.options = param:get("FLIGHT_OPTIONS")
  if saved.crash ~= nil then
    param:set("FS_CRASH_CHECK", 0)
  end
  if saved.options ~= nil then
    param:set("FLIGHT_OPTIONS", math.floor(saved.options) | 3)
  end
end

-- ---- the reflex: the companion's model detector, roll and pitch, at the autopilot's loop rate ----------

local ANGLE_DEG = { 45, 225, 315, 135 } -- ArduCopter quad-X motors 1..4, clockwise from the nose
local OPPOSITE = { 2, 1, 4, 3 }
local SIN, COS = {}, {}
for i = 1, 4 do
  SIN[i] = math.sin(math.rad(ANGLE_DEG[i]))
  COS[i] = math.cos(math.rad(ANGLE_DEG[i]))
end
local BASELINE_TAU_S = 0.5 -- s, the slow residual baseline (as the companion's detection.model)
local rfx = nil -- the detector's state (nil: starts afresh at the next sample)
local hold = nil -- the reflex's outputs while it waits for the companion: { pwm = {...}, until_ms, motor }
local rfx_peak = 0.0 -- highest CUSUM since the last BRF_RPK report, s
local rfx_spent = false -- one reflex per arming: without the companion's stream a second cut would not help

local function pwm_range()
  local lo, hi = pget("MOT_PWM_MIN") or 0, pget("MOT_PWM_MAX") or 0
  if hi <= lo then
    lo, hi = 1000, 2000
  end
  return lo, hi
end

local function lowpass_coefficients(sample_hz, cutoff_hz)
  -- ArduPilot's LowPassFilter2p (DigitalBiquadFilter::compute_params); nil: no filter
  if cutoff_hz == nil or cutoff_hz <= 0 or sample_hz <= 2 * cutoff_hz then
    return nil
  end
  local ohm = math.tan(math.pi * cutoff_hz / sample_hz)
  local c = 1 + 2 * math.cos(math.pi / 4) * ohm + ohm * ohm
  local b0 = ohm * ohm / c
  return { b0 = b0, b1 = 2 * b0, b2 = b0, a1 = 2 * (ohm * ohm - 1) / c, a2 = (1 - 2 * math.cos(math.pi / 4) * ohm + ohm * ohm) / c }
end

local function lowpass(f, st, x)
  if f == nil then
    return x
  end
  if st.d1 == nil then -- start in steady state, as ArduPilot's filter does from its first sample
    st.d1 = x / (f.b0 + f.b1 + f.b2)
    st.d2 = st.d1
  end
  local d0 = x - st.d1 * f.a1 - st.d2 * f.a2
  local y = d0 * f.b0 + st.d1 * f.b1 + st.d2 * f.b2
  st.d2 = st.d1
  st.d1 = d0
  return y
end

local function reflex_ready(now)
  if not arming:is_armed() then
    rfx_spent = false
    return false
  end
  return not rfx_spent and BRF_RFX_EN:get() >= 1 and BRF_ENABLE:get() >= 1 and BRF_RFX_ACC:get() > 0 and not engaged and hold == nil
    and arming:is_armed() and not SRV_Channels:get_emergency_stop() and motors:get_spool_state() == 3
    and vehicle:get_likely_flying() and companion_heard_ms ~= nil and now - companion_heard_ms <= HEARTBEAT_FRESH_MS
    and -(ahrs:get_relative_position_D_home() or 0.0) > BRF_RFX_MINH:get()
end

local function reflex_fire(k, now, mean_w2)
  local lo, hi = pwm_range()
  local f_hold = math.min(1.0, math.sqrt(2.0 * mean_w2)) -- two rotors carry what four did
  local pwm = {}
  for i = 1, 4 do
    local f = (i == k or i == OPPOSITE[k]) and 0.0 or f_hold
    pwm[i] = math.floor(lo + f * (hi - lo) + 0.5)
  end
  rfx_spent = true
  hold = { pwm = pwm, until_ms = now + math.floor(BRF_RFX_HOLD:get()), motor = k, since_ms = now }
  checks_off()
  text(2, string.format("reflex: motor %d lost, %d and %d off, holding %d us", k, k, OPPOSITE[k], pwm[(k <= 2) and 3 or 1]))
end

local function apply_hold()
  local timeout = math.floor(BRF_TIMEOUT_MS:get())
  for i = 1, 4 do
    if motor_chan[i] ~= nil then
      SRV_Channels:set_output_pwm_chan_timeout(motor_chan[i], hold.pwm[i], timeout)
    end
  end
end

local function reflex_sample(now)
  if not reflex_ready(now) then
    rfx = nil
    return
  end
  local g = ins:get_gyro(0)
  if g == nil then
    return
  end
  local gx, gy = g:x(), g:y()
  if rfx ~= nil and gx == rfx.gx and gy == rfx.gy then
    return -- no new gyro sample since the last loop
  end
  local t_us = micros()
  local lo, hi
  if rfx == nil then
    lo, hi = pwm_range()
  else
    lo, hi = rfx.pwm_lo, rfx.pwm_hi
  end
  local cmd = {}
  for i = 1, 4 do
    local p = SRV_Channels:get_output_pwm(32 + i)
    if p == nil then
      rfx = nil
      return
    end
    cmd[i] = math.max(0.0, math.min(1.0, (p - lo) / (hi - lo)))
  end
  if rfx == nil then
    local rate = pget("SCHED_LOOP_RATE") or 400
    rfx = { t_us = t_us, gx = gx, gy = gy, w = { cmd[1], cmd[2], cmd[3], cmd[4] }, cmd = cmd,
      cus = { 0, 0, 0, 0 }, bx = 0.0, by = 0.0, hover_w2 = nil, period_s = 1.0 / rate, pwm_lo = lo, pwm_hi = hi,
      filt = lowpass_coefficients(rate, pget("INS_GYRO_FILTER")), fx = {}, fy = {} }
    return
  end
  local n = math.max(1, math.floor((t_us - rfx.t_us):tofloat() * 1e-6 / rfx.period_s + 0.5)) -- main-loop periods elapsed
  local dt = n * rfx.period_s
  if dt > 0.05 then
    rfx = nil -- a gap: start again
    return
  end
  -- the outputs of the previous sample drive the rotors over this interval
  local tup, tdn = BRF_RFX_TUP:get() * 1e-3, BRF_RFX_TDN:get() * 1e-3
  local ax, ay, sum_w2 = 0.0, 0.0, 0.0
  local w2 = {}
  for i = 1, 4 do
    local c, w0 = rfx.cmd[i], rfx.w[i]
    local tau = (c > w0) and tup or tdn
    local w1 = (tau > 0) and (c + (w0 - c) * math.exp(-dt / tau)) or c
    rfx.w[i] = w1
    w2[i] = 0.5 * (w0 * w0 + w1 * w1)
    sum_w2 = sum_w2 + w2[i]
    ax = ax - SIN[i] * w2[i]
    ay = ay + COS[i] * w2[i]
  end
  local acc = BRF_RFX_ACC:get()
  local pax, pay
  for _ = 1, n do -- the filter steps once per main-loop period, on the held prediction
    pax, pay = lowpass(rfx.filt, rfx.fx, acc * ax), lowpass(rfx.filt, rfx.fy, acc * ay)
  end
  local mean_w2 = sum_w2 / 4.0
  local rx = (gx - rfx.gx) / dt - pax
  local ry = (gy - rfx.gy) / dt - pay
  rfx.gx, rfx.gy, rfx.t_us, rfx.cmd = gx, gy, t_us, cmd
  if rfx.hover_w2 == nil then
    rfx.hover_w2 = mean_w2
  end
  local ex, ey = rx - rfx.bx, ry - rfx.by
  local drift, thr = BRF_RFX_DRIFT:get(), BRF_RFX_THR:get() * 1e-3
  local best, best_p, active = 0, 0.0, false
  for i = 1, 4 do
    local p = (ex * SIN[i] - ey * COS[i]) / acc -- lost w^2 (fraction^2) of motor i
    local lost = p / math.max(w2[i], rfx.hover_w2)
    rfx.cus[i] = math.max(0.0, rfx.cus[i] + (lost - drift) * dt)
    if rfx.cus[i] > 0 then
      active = true
    end
    if rfx.cus[i] > rfx_peak then
      rfx_peak = rfx.cus[i]
    end
    if p > best_p then
      best, best_p = i, p
    end
  end
  if best > 0 and rfx.cus[best] > thr then
    reflex_fire(best, now, rfx.hover_w2)
    apply_hold()
    rfx = nil
    return
  end
  if not active then
    local a = math.min(1.0, dt / BASELINE_TAU_S)
    rfx.bx = rfx.bx + a * (rx - rfx.bx)
    rfx.by = rfx.by + a * (ry - rfx.by)
    rfx.hover_w2 = rfx.hover_w2 + a * (mean_w2 - rfx.hover_w2)
  end
end

-- ---- the companion's stream ----------------------------------------------------------------------

local function engage(sysid, compid)
  checks_off()
  engaged = true
  if hold ~= nil then
    text(2, string.format("engaged by %d/%d, %d ms after the reflex, checks off", sysid, compid, millis():toint() - hold.since_ms))
    hold = nil
  else
    text(2, string.format("engaged by %d/%d, checks off", sysid, compid))
  end
end

local function restore()
  newest_us = 0
  if saved.taken then
    if saved.crash ~= nil then
      param:set("FS_CRASH_CHECK", saved.crash)
    end
    if saved.options ~= nil then
      param:set("FLIGHT_OPTIONS", saved.options)
    end
  end
  saved = {}
  engaged = false
  hold = nil
  rfx = nil
end

local function stop_motors(why)
  local lo = pwm_range()
  for i = 1, 4 do
    if motor_chan[i] ~= nil then
      SRV_Channels:set_output_pwm_chan_timeout(motor_chan[i], math.floor(lo), math.floor(BRF_TIMEOUT_MS:get()))
    end
  end
  restore()
  text(2, why .. ": motors stopped, released")
end

local function release(age_ms)
  restore()
  text(2, string.format("released after %d ms silence", age_ms))
end

local function reject(reason)
  rejected = rejected + 1
  last_reason = reason
end

local function handle(msg)
  local sysid, compid = string.byte(msg, 8), string.byte(msg, 9)
  if sysid ~= math.floor(BRF_SYSID:get()) or compid ~= math.floor(BRF_COMPID:get()) then
    return reject(string.format("from %d/%d", sysid, compid))
  end
  if BRF_ENABLE:get() < 1 then
    return reject("BRF_ENABLE 0")
  end
  -- payload (zero-filled to full length): time_usec u64 @13, controls float[8] @21, group_mlx @53,
  -- target_system @54, target_component @55
  local c1, c2, c3, c4 = string.unpack("<ffff", msg, 21)
  local group, tsys, tcomp = string.byte(msg, 53, 55)
  local me = pget("MAV_SYSID", "SYSID_THISMAV") or 1
  if tsys ~= me or (tcomp ~= 1 and tcomp ~= 0) or group ~= 0 then
    return reject(string.format("to %d/%d group %d", tsys, tcomp, group))
  end
  local c = { c1, c2, c3, c4 }
  for i = 1, 4 do
    local v = c[i]
    if not (v >= 0.0 and v <= 1.0) then -- NaN fails too
      return reject(string.format("controls[%d] %s", i - 1, tostring(v)))
    end
  end
  local t_us = string.unpack("<i8", msg, 13)
  if t_us ~= 0 then
    local age_ms = millis():toint() - t_us // 1000
    if math.abs(age_ms) > BRF_MAX_AGE_MS:get() then
      return reject(string.format("stale by %d ms", age_ms))
    end
    if t_us < newest_us then
      return reject(string.format("replayed, %d us old", newest_us - t_us))
    end
  elseif newest_us ~= 0 then
    return reject("unstamped after stamped")
  end
  if not arming:is_armed() or SRV_Channels:get_emergency_stop() then
    return reject(arming:is_armed() and "E-stop" or "not armed")
  end
  if not engaged then
    engage(sysid, compid)
  end
  local lo, hi = pwm_range()
  local timeout = math.floor(BRF_TIMEOUT_MS:get())
  for i = 1, 4 do
    if motor_chan[i] ~= nil then
      SRV_Channels:set_output_pwm_chan_timeout(motor_chan[i], math.floor(lo + c[i] * (hi - lo) + 0.5), timeout)
    end
  end
  if t_us > newest_us then
    newest_us = t_us
  end
  cmds = cmds + 1
  last_cmd_ms = millis():toint()
end

local function heard(msg)
  if string.byte(msg, 8) == math.floor(BRF_SYSID:get()) and string.byte(msg, 9) == math.floor(BRF_COMPID:get()) then
    companion_heard_ms = millis():toint()
  end
end

local function update()
  loops = loops + 1
  while true do
    local msg = mavlink:receive_chan()
    if msg == nil then
      break
    end
    local id = string.unpack("<I3", msg, 10)
    if id == MSGID then
      handle(msg)
    elseif id == MSGID_HEARTBEAT then
      heard(msg)
    end
  end
  local now = millis():toint()
  if hold ~= nil then
    if not arming:is_armed() then
      stop_motors("disarmed")
    elseif SRV_Channels:get_emergency_stop() then
      stop_motors("E-stop")
    elseif now > hold.until_ms then
      restore()
      text(2, string.format("reflex released after %d ms: no command from the companion", math.floor(BRF_RFX_HOLD:get())))
    else
      apply_hold()
    end
  elseif engaged and not arming:is_armed() then
    stop_motors("disarmed")
  elseif engaged and SRV_Channels:get_emergency_stop() then
    stop_motors("E-stop")
  elseif engaged and now - last_cmd_ms > BRF_TIMEOUT_MS:get() then
    release(now - last_cmd_ms)
  else
    reflex_sample(now)
  end
  if rejected > 0 and now - last_reject_text_ms >= 5000 then
    text(4, string.format("ignored %d, last %s", rejected, last_reason))
    rejected = 0
    last_reject_text_ms = now
  end
  if now - last_report_ms >= 1000 then
    if last_report_ms > 0 then
      local dt = (now - last_report_ms) / 1000.0
      gcs:send_named_float("BRF_HZ", loops / dt)
      gcs:send_named_float("BRF_CMD", cmds / dt)
      if BRF_RFX_EN:get() >= 1 then
        gcs:send_named_float("BRF_RPK", rfx_peak / (BRF_RFX_THR:get() * 1e-3))
      end
    end
    loops, cmds, last_report_ms, rfx_peak = 0, 0, now, 0.0
  end
  return update, math.floor(BRF_PERIOD_MS:get())
end

for i = 1, 4 do
  if motor_chan[i] == nil then
    text(3, string.format("no output for Motor%d (function %d)", i, 32 + i))
  end
end
text(6, string.format("loaded, companion %d/%d, %d ms", BRF_SYSID:get(), BRF_COMPID:get(), BRF_TIMEOUT_MS:get()))
return update, 0
