// A charge point written against ocpp-rpc (an OCPP-J implementation this project did not write), in strictMode:
// every call and answer either way is validated against the OCPP schemas ocpp-rpc ships. It connects with a
// credentials card of `python -m services.launch --external-charge-points`, sets its clock from
// BootNotification and lets it run at wall rate, plugs in an EV that announces +-MAX_KW, applies a
// SetChargingProfile only when its schedule is active in its own clock, and reports the power it applied.
// On SIGTERM (or after --seconds) it writes what it saw to --out and exits.
//
//   node station.js --card 7.json --protocol ocpp2.1 --token EV000007 --max-kw 11 --out report.json
'use strict';

const fs = require('fs');
const { RPCClient, createValidator } = require('ocpp-rpc');

// ocpp-rpc 2.2.1 ships the OCPP 2.1 schemas under the ids `urn:<Action>Request`/`Response`, while its client looks
// them up as `urn:<Action>.req`/`.conf` (as for 1.6 and 2.0.1), so strictMode cannot validate any 2.1 call. The
// same schemas, untouched, are registered again under the names the client asks for.
function ocpp21Validator() {
    const schemas = require('ocpp-rpc/lib/schemas/ocpp2_1.json').map((schema) => ({
        ...schema,
        $id: schema.$id.replace(/Request$/, '.req').replace(/Response$/, '.conf'),
    }));
    return createValidator('ocpp2.1', schemas);
}

function option(name, fallback) {
    const at = process.argv.indexOf(`--${name}`);
    return at >= 0 ? process.argv[at + 1] : fallback;
}

const card = JSON.parse(fs.readFileSync(option('card'), 'utf8'));
const protocol = option('protocol', 'ocpp2.0.1');
const token = option('token');
const maxKw = Number(option('max-kw', '11'));
const out = option('out');
const seconds = Number(option('seconds', '600'));

const report = {
    protocol, profiles: 0, active: 0, inactive: [], max_abs_watts: 0, over_limit: 0,
    strict_failures: [], call_errors: [], token_status: null, boot_status: null,
};
let clock = null; // [ms of the station clock at `at`, performance.now() then]
const now = () => new Date(clock[0] + (performance.now() - clock[1]));
const stamp = () => now().toISOString();

const cli = new RPCClient({
    endpoint: card.url.slice(0, card.url.lastIndexOf('/')),
    identity: card.charge_point_id,
    password: card.password,
    protocols: [protocol],
    strictMode: true,
    strictModeValidators: protocol === 'ocpp2.1' ? [ocpp21Validator()] : [],
    reconnect: false,
    wsOpts: card.ca_file ? { ca: fs.readFileSync(card.ca_file), minVersion: 'TLSv1.2' } : {},
});
cli.on('strictValidationFailure', (event) => {
    report.strict_failures.push({ method: event.method, error: String(event.error && event.error.message) });
});

async function call(method, params) {
    try {
        return await cli.call(method, params);
    } catch (error) {
        report.call_errors.push({ method, error: String(error.message || error) });
        return null;
    }
}

let seqNo = 0;
let lastWatts = 0;
const transactionId = `rpc-${card.charge_point_id}`;

function meter(watts) {
    const sampled = protocol === 'ocpp1.6'
        ? [{ value: String(Math.max(watts, 0)), measurand: 'Power.Active.Import', unit: 'W' },
           { value: '40', measurand: 'SoC', unit: 'Percent' }]
        : [{ value: Math.max(watts, 0), measurand: 'Power.Active.Import', unitOfMeasure: { unit: 'W' } },
           { value: Math.max(-watts, 0), measurand: 'Power.Active.Export', unitOfMeasure: { unit: 'W' } },
           { value: 40, measurand: 'SoC', unitOfMeasure: { unit: 'Percent' } }];
    return [{ timestamp: stamp(), sampledValue: sampled }];
}

function active(schedule) {
    const start = Date.parse(schedule.startSchedule);
    const moment = now().getTime();
    return start <= moment && moment < start + 1000 * (schedule.duration || 0);
}

cli.handle('SetChargingProfile', ({ params }) => {
    const profile = params.chargingProfile || params.csChargingProfiles;
    const schedule = Array.isArray(profile.chargingSchedule) ? profile.chargingSchedule[0] : profile.chargingSchedule;
    const period = schedule.chargingSchedulePeriod[0];
    const value = period.setpoint !== undefined ? period.setpoint : period.limit;
    const watts = schedule.chargingRateUnit === 'A' ? value * 230 : value;
    report.profiles += 1;
    report.max_abs_watts = Math.max(report.max_abs_watts, Math.abs(watts));
    if (Math.abs(watts) > maxKw * 1000 + 1e-6) report.over_limit += 1;
    if (!active(schedule)) {
        report.inactive.push({ startSchedule: schedule.startSchedule, station: stamp() });
        return { status: 'Rejected' };
    }
    report.active += 1;
    lastWatts = watts;
    setImmediate(() => reportPower());
    return { status: 'Accepted' };
});

async function reportPower() {
    if (protocol === 'ocpp1.6') {
        await call('MeterValues', { connectorId: 1, transactionId: report.transaction_id_16, meterValue: meter(lastWatts) });
        return;
    }
    seqNo += 1;
    await call('TransactionEvent', {
        eventType: 'Updated', timestamp: stamp(), triggerReason: 'ChargingRateChanged', seqNo,
        transactionInfo: { transactionId }, meterValue: meter(lastWatts),
    });
}

async function start() {
    await cli.connect();
    const station = protocol === 'ocpp1.6'
        ? { chargePointVendor: 'interop', chargePointModel: 'ocpp-rpc' }
        : { chargingStation: { vendorName: 'interop', model: 'ocpp-rpc' }, reason: 'PowerUp' };
    const boot = await call('BootNotification', station);
    report.boot_status = boot && boot.status;
    clock = [Date.parse(boot.currentTime), performance.now()];
    const idToken = protocol === 'ocpp1.6' ? token : { idToken: token, type: 'ISO14443' };
    if (protocol === 'ocpp1.6') {
        await call('StatusNotification', { connectorId: 1, errorCode: 'NoError', status: 'Preparing', timestamp: stamp() });
        const auth = await call('Authorize', { idTag: token });
        report.token_status = auth && auth.idTagInfo.status;
        const started = await call('StartTransaction', { connectorId: 1, idTag: token, meterStart: 0, timestamp: stamp() });
        report.transaction_id_16 = started && started.transactionId;
        return;
    }
    await call('StatusNotification', { timestamp: stamp(), connectorStatus: 'Occupied', evseId: 1, connectorId: 1 });
    const auth = await call('Authorize', { idToken });
    report.token_status = auth && auth.idTokenInfo.status;
    seqNo += 1;
    await call('TransactionEvent', {
        eventType: 'Started', timestamp: stamp(), triggerReason: 'Authorized', seqNo,
        transactionInfo: { transactionId }, idToken, evse: { id: 1, connectorId: 1 }, meterValue: meter(0),
    });
    const departure = new Date(now().getTime() + 8 * 3600 * 1000).toISOString();
    const needs = protocol === 'ocpp2.1'
        ? { requestedEnergyTransfer: 'DC_BPT', availableEnergyTransfer: ['DC', 'DC_BPT'], departureTime: departure,
            controlMode: 'ScheduledControl',
            v2xChargingParameters: { maxChargePower: maxKw * 1000, maxDischargePower: maxKw * 1000 },
            dcChargingParameters: { evMaxCurrent: 100, evMaxVoltage: 500, evMaxPower: maxKw * 1000,
                                    energyAmount: 30000 } }
        : { requestedEnergyTransfer: 'DC', departureTime: departure,
            dcChargingParameters: { evMaxCurrent: 100, evMaxVoltage: 500, evMaxPower: maxKw * 1000,
                                    energyAmount: 30000 } };
    await call('NotifyEVChargingNeeds', { evseId: 1, chargingNeeds: needs });
}

function finish() {
    fs.writeFileSync(out, JSON.stringify(report, null, 1));
    cli.close({ force: true }).finally(() => process.exit(0));
}

process.on('SIGTERM', finish);
setTimeout(finish, seconds * 1000);
start().then(() => {
    fs.writeFileSync(out + '.ready', 'ready');
}).catch((error) => {
    report.call_errors.push({ method: 'connect', error: String(error.message || error) });
    finish();
});
